"""A non-editable install runs without a checkout: the tokenizer demo, the bundled mixtures and the smoke recipe
read package data, never ``tests/`` or ``data/`` of a repo."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_python(tmp_path_factory) -> Path:
    """A fresh venv with the built wheel installed (no deps); the already installed dependencies are visible through
    a .pth file (not the editable install of this checkout: a .pth line does not run the .pth files it points to)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # built from a copy: the in-tree build/ and egg-info stay out of the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(
        ROOT / "omnisat_train", src / "omnisat_train", ignore=shutil.ignore_patterns("__pycache__")
    )
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp, src],
                   check=True, cwd=tmp)  # fmt: skip
    wheel = next(tmp.glob("omnisat_train-*.whl"))
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())  # fmt: skip
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    uv = Path(sys.executable).parent / "uv"
    installer = ([str(uv), "pip", "install", "-p", str(py)] if uv.exists()  # into the new venv, scripts in its bin/
                 else [sys.executable, "-m", "pip", "install", "--ignore-installed", "--prefix", str(venv)])  # fmt: skip
    subprocess.run([*installer, "-q", "--no-deps", str(wheel)], check=True)
    where = subprocess.run([py, "-c", "import omnisat_train; print(omnisat_train.__file__)"], capture_output=True,
                           text=True, check=True, cwd=tmp).stdout.strip()  # fmt: skip
    assert where.startswith(str(site)), where  # the wheel's copy, not this checkout
    return py


def _run(py: Path, args: list[str], cwd: Path) -> str:
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([str(py), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


@pytest.mark.slow
def test_the_wheel_runs_the_tokenizer_demo_and_loads_the_mixtures(wheel_python, tmp_path):
    script = Path(wheel_python).parent / "omnisat-train"
    out = _run(wheel_python, [str(script), "tokenizer", "demo", "--steps", "10", "--out", str(tmp_path / "tok")],
               tmp_path)  # fmt: skip
    assert "values/token" in out and (tmp_path / "tok" / "tokenizer_config.json").is_file()
    assert "throughput (batch 4096, 30x7, best of 3): encode" in out
    code = "from omnisat_train.data.mixing import load_mixture; print(load_mixture('robot_human_4to1').target_ratios())"
    assert "'robot': 0.8" in _run(wheel_python, ["-c", code], tmp_path)


@pytest.mark.slow
def test_the_wheel_runs_the_smoke_recipe(wheel_python, tmp_path):
    recipe = ROOT / "recipes" / "emu3_finetune.py"  # the script only; the package it imports is the wheel's
    out = _run(wheel_python, [str(recipe), "--output_dir", str(tmp_path / "runs"), "--data.shard_dir",
                              str(tmp_path / "shards"), "--train.max_steps", "2", "--eval.every_steps", "0"],
               tmp_path)  # fmt: skip
    assert "[cpu_smoke] completed: step 2/2" in out
    assert (tmp_path / "runs" / "cpu_smoke" / "checkpoints" / "000002" / "pretrained_model").is_dir()

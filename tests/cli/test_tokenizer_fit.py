"""``omnisat-train tokenizer fit`` on a detected dataset path (npz, LeRobot), the model card it writes, and the
clear errors (exit 2, one line) for a missing or undetectable path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from omnisat_train.cli import main
from omnisat_train.tokenizer.registry import load_action_tokenizer

from .conftest import BRIDGE

TINY = ["--preset", "tiny", "--steps", "2", "--batch-size", "64", "--chunk-len", "5"]


def front_matter(card: str) -> dict:
    assert card.startswith("---\n")
    return yaml.safe_load(card.split("---\n")[1])


def test_fit_omnisat_on_npz_writes_a_model_card_and_loads(tmp_path, capsys):
    out = tmp_path / "tok"
    assert main(["tokenizer", "fit", str(BRIDGE), "--embodiment", "robot", *TINY, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and "next: omnisat-train pretokenize" in printed and str(BRIDGE) in printed
    tok = load_action_tokenizer(out)
    card = (out / "README.md").read_text()
    meta = front_matter(card)
    assert meta["library_name"] == "omnisat-train" and "action-tokenizer" in meta["tags"]
    assert meta["omnisat_train"]["content_hash"] == tok.content_hash and meta["omnisat_train"]["embodiments"] == ["robot"]
    # layout, normalization, training data, metrics
    assert "| position | 0, 1, 2 |" in card and "| gripper | 6 |" in card
    q01 = tok.stats["robot"].to_dict()["q01"][0]
    assert f"| 0 | {q01:.4g} |" in card
    assert f"- path: {BRIDGE}" in card and "- episodes: 25" in card and "- format: npz" in card
    assert "| robot | val |" in card and "MAE original units" in card


def test_fit_baseline_on_a_lerobot_dataset(lerobot_bridge, tmp_path):
    out = tmp_path / "binning"
    assert main(["tokenizer", "fit", str(lerobot_bridge), "--kind", "binning", "--embodiment", "robot",
                 "--chunk-len", "5", "--out", str(out)]) == 0  # fmt: skip
    tok = load_action_tokenizer(out)
    assert tok.embodiments == ["robot"] or list(tok.embodiments) == ["robot"]
    card = (out / "README.md").read_text()
    assert front_matter(card)["omnisat_train"]["kind"] == "per_embodiment" and "- format: lerobot" in card
    assert (out / "robot" / "README.md").is_file()  # the member directory carries its own card


def test_the_older_npz_form_still_works(tmp_path):
    out = tmp_path / "tok"
    assert main(["tokenizer", "fit", "--npz", str(BRIDGE), "--kind", "binning", "--chunk-len", "5",
                 "--out", str(out)]) == 0  # fmt: skip
    assert json.loads((out / "tokenizer_config.json").read_text())["kind"] == "per_embodiment"


def test_a_missing_path_exits_2_with_one_line(tmp_path):
    """The console entry point as a user runs it: a one-line message on stderr, no traceback."""
    run = subprocess.run([sys.executable, "-m", "omnisat_train.cli", "tokenizer", "fit", str(tmp_path / "no.npz"),
                          "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip() == f"omnisat-train tokenizer: error: {tmp_path / 'no.npz'}: no such file or directory"


def test_a_folder_that_is_no_dataset_is_refused(tmp_path, capsys):
    assert main(["tokenizer", "fit", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "not a dataset this tool can detect" in capsys.readouterr().err


def test_unknown_file_type_is_refused(tmp_path, capsys):
    bad = tmp_path / "actions.csv"
    bad.write_text("1,2,3\n")
    assert main(["tokenizer", "fit", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "unknown dataset file type" in capsys.readouterr().err


DATA = Path(__file__).resolve().parents[1] / "data"
RLDS = DATA / "bridge_widowx_octo_debug" / "originals" / "bridge_dataset-train.tfrecord-00000-of-00001"
HDF5 = DATA / "robomimic_bridge" / "bridge_robomimic.hdf5"


@pytest.mark.parametrize(("path", "fmt", "extra", "episodes"), [
    (RLDS, "rlds", ["--fps", "5"], 2),      # RLDS stores no rate: given
    (RLDS.parent, "rlds", ["--fps", "5"], 2),  # a folder of shards
    (HDF5, "hdf5", [], 3),                   # robomimic records its control rate
])  # fmt: skip
def test_fit_detects_rlds_and_robomimic(tmp_path, path, fmt, extra, episodes):
    from omnisat_train.cli.dataset import detect_format

    assert detect_format(path) == fmt
    out = tmp_path / "tok"
    assert main(["tokenizer", "fit", str(path), "--kind", "binning", "--chunk-len", "5", *extra, "--out", str(out)]) == 0
    card = (out / "README.md").read_text()
    assert f"- format: {fmt}" in card and f"- episodes: {episodes}" in card


def test_rlds_without_a_rate_asks_for_fps(tmp_path, capsys):
    assert main(["tokenizer", "fit", str(RLDS), "--out", str(tmp_path / "o")]) == 2
    assert "records no control rate; pass --fps" in capsys.readouterr().err


def test_fit_with_the_place_coder_and_inspect_it(tmp_path, capsys):
    out = tmp_path / "tok"
    assert main(["tokenizer", "fit", str(BRIDGE), "--embodiment", "robot", *TINY, "--coder", "place",
                 "--out", str(out)]) == 0  # fmt: skip
    assert (out / "place_coder.safetensors").is_file() and not (out / "bpe.json").exists()
    tok = load_action_tokenizer(out)
    assert tok.config.coder == "place" and set(tok.place) == {"robot"}
    capsys.readouterr()
    assert main(["tokenizer", "inspect", "--tokenizer", str(out)]) == 0
    shown = capsys.readouterr().out
    assert '"coder": "place"' in shown and f'"vocab_size": {tok.vocab_size}' in shown

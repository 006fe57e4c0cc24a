"""Model cards of every action tokenizer kind (and that each kind still loads with its card beside it), and
``push_to_hub`` offline: what would be uploaded, and the directories it refuses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from omnisat_train.cli import main
from omnisat_train.cli.dataset import CLIError
from omnisat_train.cli.hub import push_to_hub
from omnisat_train.tokenizer.baselines import BEASTTokenizer, BinningTokenizer, FASTTokenizer
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import EmbodimentData
from omnisat_train.tokenizer.registry import fit_action_tokenizer, load_action_tokenizer
from omnisat_train.training.model_card import write_checkpoint_card

ROBOT = ActionLayout(dim=7, position=(0, 1, 2), rotation=(3, 4, 5), gripper=(6,))


def _walks(n: int, t: int, d: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.normal(0, 0.05, (t, d)), axis=0).astype(np.float32) for _ in range(n)]


def _front(directory: Path) -> dict:
    return yaml.safe_load((directory / "README.md").read_text().split("---\n")[1])


@pytest.mark.parametrize("cls", [FASTTokenizer, BEASTTokenizer, BinningTokenizer])
def test_every_baseline_kind_saves_a_card_and_loads_beside_it(cls, tmp_path):
    tok = cls.fit(_walks(12, 40, 7, 0), ROBOT, embodiment="robot", chunk_len=10, stride=2)
    tok.save_pretrained(tmp_path / "tok")
    meta = _front(tmp_path / "tok")
    assert meta["library_name"] == "omnisat-train" and meta["omnisat_train"]["kind"] == cls.kind
    assert meta["omnisat_train"]["content_hash"] == tok.content_hash
    card = (tmp_path / "tok" / "README.md").read_text()
    assert "| position | 0, 1, 2 |" in card and "## Config" in card and "No fit report" in card
    for back in (cls.from_pretrained(tmp_path / "tok"), load_action_tokenizer(tmp_path / "tok")):
        assert back.content_hash == tok.content_hash


def test_per_embodiment_and_omnisat_cards(tmp_path):
    from omnisat_train.tokenizer.config import preset

    data = [EmbodimentData("robot", _walks(12, 40, 7, 0), ROBOT),
            EmbodimentData("hand", _walks(12, 40, 4, 1), ActionLayout(dim=4, extra={"fingers": (0, 1, 2, 3)}))]
    multi = fit_action_tokenizer("beast", data, None, chunk_len=10)
    multi.save_pretrained(tmp_path / "multi")
    meta = _front(tmp_path / "multi")["omnisat_train"]
    assert meta["kind"] == "per_embodiment" and meta["member_kind"] == "beast"
    assert meta["embodiments"] == ["hand", "robot"]
    card = (tmp_path / "multi" / "README.md").read_text()
    assert "## Embodiment `robot`: 7-D actions" in card and "| fingers | 0, 1, 2, 3 |" in card
    assert load_action_tokenizer(tmp_path / "multi").content_hash == multi.content_hash

    omni = fit_action_tokenizer("omnisat", data, preset("tiny", chunk_len=10, steps=2, batch_size=32), progress=False)
    omni.save_pretrained(tmp_path / "omni")
    card = (tmp_path / "omni" / "README.md").read_text()
    assert _front(tmp_path / "omni")["omnisat_train"]["kind"] == "omnisat" and "| robot | train |" in card
    assert load_action_tokenizer(tmp_path / "omni").content_hash == omni.content_hash


# --------------------------------------------------------------------------------------------- push_to_hub


@pytest.fixture
def fake_hub(monkeypatch):
    """HfApi's network methods replaced by recorders: what would be created and uploaded."""
    from huggingface_hub import HfApi

    calls: dict[str, list] = {"create_repo": [], "upload_folder": []}

    def create_repo(self, repo_id, **kw):
        calls["create_repo"].append((repo_id, kw))

    def upload_folder(self, *, repo_id, folder_path, **kw):
        files = sorted(p.relative_to(folder_path).as_posix() for p in Path(folder_path).rglob("*") if p.is_file())
        calls["upload_folder"].append({"repo_id": repo_id, "folder": Path(folder_path), "files": files, **kw})

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    return calls


def _fake_checkpoint(root: Path) -> Path:
    """A checkpoint tree as save_checkpoint lays it out (the files push looks at, and some weights)."""
    pm, state = root / "checkpoints" / "000002" / "pretrained_model", root / "checkpoints" / "000002" / "training_state"
    pm.mkdir(parents=True)
    state.mkdir()
    (pm / "omnisat_checkpoint.json").write_text(json.dumps({"step": 2}))
    (pm / "model.safetensors").write_bytes(b"weights")
    (state / "progress.json").write_text("{}")
    (state / "optimizer_state.safetensors").write_bytes(b"moments")
    write_checkpoint_card(pm, step=2, run_config={"name": "cpu_smoke", "data": {"mixture": "m.yaml"}})
    return pm.parent


def test_push_a_tokenizer(fake_hub, tmp_path):
    tok = BinningTokenizer.fit(_walks(12, 40, 7, 0), ROBOT, embodiment="robot", chunk_len=10, stride=2)
    tok.save_pretrained(tmp_path / "tok")
    push_to_hub(tmp_path / "tok", "me/binning-robot", private=True, commit_message="first")
    assert fake_hub["create_repo"] == [("me/binning-robot", {"repo_type": "model", "private": True, "exist_ok": True})]
    (up,) = fake_hub["upload_folder"]
    assert up["repo_id"] == "me/binning-robot" and up["commit_message"] == "first"
    assert up["files"] == ["README.md", "state.safetensors", "tokenizer_config.json"]


def test_push_a_checkpoint_uploads_pretrained_model_only_unless_asked(fake_hub, tmp_path):
    ckpt = _fake_checkpoint(tmp_path / "run")
    assert main(["push", str(ckpt), "me/policy"]) == 0
    (up,) = fake_hub["upload_folder"]
    assert up["folder"] == ckpt / "pretrained_model" and "training_state" not in str(up["files"])
    assert up["files"] == ["README.md", "model.safetensors", "omnisat_checkpoint.json"]

    fake_hub["upload_folder"].clear()
    push_to_hub(ckpt, "me/policy", include_training_state=True)
    assert [u["path_in_repo"] for u in fake_hub["upload_folder"][1:]] == ["training_state"]
    assert fake_hub["upload_folder"][1]["files"] == ["optimizer_state.safetensors", "progress.json"]


def test_push_refuses_what_is_not_a_complete_artifact(fake_hub, tmp_path, capsys):
    ckpt = _fake_checkpoint(tmp_path / "run")
    (ckpt / "pretrained_model" / "README.md").unlink()
    with pytest.raises(CLIError, match="no model card"):
        push_to_hub(ckpt, "me/policy")
    partial = tmp_path / "run" / "checkpoints" / ".tmp-000004"
    partial.mkdir()
    with pytest.raises(CLIError, match="partial write"):
        push_to_hub(partial, "me/policy")
    (tmp_path / "empty").mkdir()
    assert main(["push", str(tmp_path / "empty"), "me/x"]) == 2
    assert "not an omnisat-train artifact" in capsys.readouterr().err
    tok = tmp_path / "tok"
    BinningTokenizer.fit(_walks(12, 40, 7, 0), ROBOT, embodiment="robot", chunk_len=10, stride=2).save_pretrained(tok)
    (tok / "state.safetensors").write_bytes(b"truncated")
    with pytest.raises(CLIError, match="does not load"):
        push_to_hub(tok, "me/x")
    assert fake_hub["create_repo"] == [] and fake_hub["upload_folder"] == []  # nothing was sent

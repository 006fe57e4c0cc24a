"""The smoke build is a cache: a complete build is reused from anywhere it is moved, another version's is rebuilt."""

import json
import shutil

import pytest
import torch

from omnisat_train.smoke import build as smoke_mod
from omnisat_train.smoke.build import MANIFEST, SMOKE_VERSION, build_smoke_shards, load_smoke_artifacts


def test_a_moved_build_is_reused(smoke, tmp_path):
    stored = json.loads((smoke.root / MANIFEST).read_text())
    assert stored["version"] == SMOKE_VERSION
    assert not any(str(v).startswith("/") for v in stored["artifacts"].values())  # relative paths only
    moved = tmp_path / "moved"
    shutil.copytree(smoke.root, moved)
    art = load_smoke_artifacts(moved)
    assert art.root == moved.resolve() and art.shards == moved.resolve() / "shards"
    assert art.action_tokenizer_hash == smoke.action_tokenizer_hash
    assert (art.action_tokenizer / "tokenizer_config.json").is_file()
    assert build_smoke_shards(moved) == art  # complete: nothing rebuilt


def test_another_versions_build_is_cleared(tmp_path):
    out = tmp_path / "old"
    for part in ("action_tokenizer", "shards/robot", "tokenized/abc"):
        (out / part).mkdir(parents=True)
        (out / part / "stale.json").write_text("{}")
    (out / MANIFEST).write_text(json.dumps({"version": SMOKE_VERSION - 1, "artifacts": {}}))
    (out / "notes.txt").write_text("a user's file")
    assert load_smoke_artifacts(out) is None
    smoke_mod._clear_other_version(out)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]  # only what a build writes is removed

    # A partial build of this version (no manifest yet) is kept, to be resumed.
    (out / "action_tokenizer").mkdir()
    (out / smoke_mod.BUILDING).write_text(json.dumps({"version": SMOKE_VERSION}))
    smoke_mod._clear_other_version(out)
    assert (out / "action_tokenizer").is_dir()

    # Parts with no version mark at all (an interrupted build of an older version): cleared too.
    (out / smoke_mod.BUILDING).unlink()
    smoke_mod._clear_other_version(out)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def _set_bytes(root) -> dict[str, bytes]:
    """Every shard, journal and manifest of both shard sets (not norm_stats/report: identical by construction)."""
    return {
        f"{p.parent.name}/{p.name}": p.read_bytes()
        for p in sorted(root.glob("*/*"))
        if p.name.startswith("shard-") or p.name == "meta.json"
    }


def test_an_interrupted_build_resumes(smoke, tmp_path, monkeypatch):
    """Killed inside pretokenization (after 3 shards) on the first build: the rerun resumes those shards (the VQ
    model loaded back from vqvae/ fingerprints as the in-memory one did) and ends equal to an uninterrupted build."""
    from omnisat_train.data import pretokenize as pretokenize_mod

    real, calls = pretokenize_mod._write_shard, []

    def killed_after_three(*args, **kwargs):
        calls.append(args[3])
        if len(calls) > 3:
            raise KeyboardInterrupt("kill -9")
        return real(*args, **kwargs)

    out = tmp_path / "smoke"
    monkeypatch.setattr(pretokenize_mod, "_write_shard", killed_after_three)
    with pytest.raises(KeyboardInterrupt):
        build_smoke_shards(out)
    monkeypatch.undo()
    assert load_smoke_artifacts(out) is None  # no manifest: incomplete
    assert len(list((out / "shards").glob("*/shard-*.json"))) == 3

    art = build_smoke_shards(out)
    assert art.action_tokenizer_hash == smoke.action_tokenizer_hash
    assert _set_bytes(art.shards) == _set_bytes(smoke.shards)
    assert not (out / smoke_mod.BUILDING).exists()


def test_a_killed_part_write_leaves_nothing_half_written(tmp_path, monkeypatch):
    """A VQ model save that dies after config.json (a kill mid save_pretrained) leaves no vqvae/ to load."""
    from transformers import Emu3VQVAE

    real = Emu3VQVAE.save_pretrained

    def dies_after_config(self, path, *args, **kwargs):
        self.config.save_pretrained(path)
        raise KeyboardInterrupt("kill -9")

    monkeypatch.setattr(Emu3VQVAE, "save_pretrained", dies_after_config)
    with pytest.raises(KeyboardInterrupt):
        smoke_mod._load_or_build_vqvae(tmp_path / "vqvae")
    assert not (tmp_path / "vqvae").exists() and not list(tmp_path.iterdir())
    monkeypatch.setattr(Emu3VQVAE, "save_pretrained", real)
    built = smoke_mod._load_or_build_vqvae(tmp_path / "vqvae")
    loaded = smoke_mod._load_or_build_vqvae(tmp_path / "vqvae")
    assert all(torch.equal(a, b) for a, b in zip(built.state_dict().values(), loaded.state_dict().values()))


def test_an_unreadable_manifest_is_rebuilt_not_a_crash(tmp_path):
    """A cut manifest (full disk, a hand edit): the build is of unknown version, so it is cleared for a rebuild."""
    out = tmp_path / "cut"
    (out / "shards" / "robot").mkdir(parents=True)
    (out / MANIFEST).write_text(json.dumps({"version": SMOKE_VERSION, "artifacts": {}})[:25])
    assert load_smoke_artifacts(out) is None
    smoke_mod._clear_other_version(out)
    assert list(out.iterdir()) == []

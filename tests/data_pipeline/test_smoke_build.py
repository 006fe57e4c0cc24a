"""The smoke build is a cache: a complete build is reused from anywhere it is moved, another version's is rebuilt."""

import json
import shutil

from omnisat_train import smoke as smoke_mod
from omnisat_train.smoke import MANIFEST, SMOKE_VERSION, build_smoke_shards, load_smoke_artifacts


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

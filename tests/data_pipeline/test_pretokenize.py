"""Pretokenization on the real bundled episodes: bad-episode report, crash + resume, rank split, refusals."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from omnisat_train.data.embodiment import EmbodimentSpec, SourceSpec, load_embodiment_specs
from omnisat_train.data.pretokenize import finalize_shard_set, pretokenize, pretokenize_embodiment
from omnisat_train.data.shard_format import ShardFormatError
from omnisat_train.data.shards import ShardSet
from omnisat_train.data.spec_episodes import read_spec_episodes
from omnisat_train.data.tokenization import load_tokenizers
from omnisat_train.smoke.build import SMOKE_DATA_DIR
from omnisat_train.tokenizer.fit import EmbodimentData
from omnisat_train.tokenizer.registry import fit_action_tokenizer


def shard_bytes(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.glob("shard-*.tar"))}


@pytest.fixture(scope="module")
def clean_run(smoke_specs, smoke_episodes, smoke_tokenizers, tmp_path_factory):
    """An uninterrupted single-process run of the robot set, 3 episodes per shard (9 shards)."""
    out = tmp_path_factory.mktemp("clean")
    pretokenize([smoke_specs["robot"]], smoke_tokenizers, out, episodes=smoke_episodes, episodes_per_shard=3,
                progress=False)  # fmt: skip
    return out / "robot"


def test_bad_episodes_are_skipped_and_reported(smoke_specs, smoke_tokenizers, tmp_path):
    """A copy of the first 8 Bridge episodes with a NaN, a 3-step episode and an all-black keyframe."""
    with np.load(SMOKE_DATA_DIR / "bridge_widowx.npz") as z:
        arrays = {k: z[k] for k in z.files}
    with np.load(SMOKE_DATA_DIR / "bridge_widowx_images.npz") as z:
        images = {k: z[k] for k in z.files}
    rows = slice(0, 80)  # episodes 0-7, 10 steps each
    action, image = arrays["action"][rows].copy(), images["image_0"][rows].copy()
    action[3 * 10 + 4, 2] = np.nan  # episode 3: NaN at step 4
    image[6 * 10 + 5] = 0  # episode 6: the keyframe at step 5 is all-zero padding
    keep = np.ones(80, dtype=bool)
    keep[5 * 10 + 3 : 6 * 10] = False  # episode 5: only its first 3 steps remain
    lengths = np.array([10, 10, 10, 10, 10, 3, 10, 10])
    np.savez(tmp_path / "bridge.npz", action=action[keep], episode_language=arrays["episode_language"][:8],
             episode_ends=np.cumsum(lengths), fps=arrays["fps"])  # fmt: skip
    np.savez(tmp_path / "bridge_images.npz", image_0=image[keep], episode_ends=np.cumsum(lengths))
    robot = smoke_specs["robot"]
    source = SourceSpec("npz", str(tmp_path / "bridge.npz"),
                        {"frames_path": str(tmp_path / "bridge_images.npz"), "instruction_key": "episode_language"})  # fmt: skip
    spec = dataclasses.replace(robot, source=source)

    metas = pretokenize([spec], smoke_tokenizers, tmp_path / "out", episodes_per_shard=4, progress=False)
    report = json.loads((tmp_path / "out" / "robot" / "report.json").read_text())
    reasons = {r["episode_id"]: r["reason"] for r in report["skipped"]}
    assert sorted(reasons) == ["bridge/3", "bridge/5", "bridge/6"]
    assert "non-finite" in reasons["bridge/3"] and "step 4" in reasons["bridge/3"]
    assert reasons["bridge/5"].startswith("too short: 3 steps")
    assert reasons["bridge/6"] == "missing frames: view 'image_0' at step 5 is all-zero padding"
    counts = metas["robot"]["counts"]
    assert (counts["episodes_in_source"], counts["episodes"], counts["skipped"]) == (8, 5, 3)
    written = [e.episode_id for e in ShardSet.open(tmp_path / "out" / "robot")]
    assert written == ["bridge/0", "bridge/1", "bridge/2", "bridge/4", "bridge/7"]


def test_resume_after_a_crash_is_exact(clean_run, smoke_specs, smoke_episodes, smoke_tokenizers, tmp_path):
    """Kill the run inside shard 4 (the VQ encoder dies), leave a stale temp file as a SIGKILL would, resume."""

    class DiesAfter:
        def __init__(self, inner, calls):
            self.inner, self.calls = inner, calls

        def __getattr__(self, name):  # the same VQ model, normalization... (and so the same fingerprint)
            return getattr(self.inner, name)

        def encode(self, images):
            self.calls -= 1
            if self.calls < 0:
                raise KeyboardInterrupt("killed")
            return self.inner.encode(images)

    spec = smoke_specs["robot"]
    dying = dataclasses.replace(smoke_tokenizers, frames=DiesAfter(smoke_tokenizers.frames, calls=4))
    with pytest.raises(KeyboardInterrupt):
        pretokenize_embodiment(spec, dying, tmp_path, episodes=smoke_episodes["robot"], episodes_per_shard=3,
                               progress=False)  # fmt: skip
    root = tmp_path / "robot"
    assert sorted(p.name for p in root.glob("shard-*.json")) == [f"shard-00000{i}.json" for i in range(4)]
    (root / ".shard-000004.tar.0123456789ab.tmp").write_bytes(b"half a tar")  # what SIGKILL mid-write leaves
    with pytest.raises(ShardFormatError, match="not finished yet"):
        finalize_shard_set(spec, smoke_tokenizers, tmp_path, num_episodes=25, episodes_per_shard=3)

    result = pretokenize_embodiment(spec, smoke_tokenizers, tmp_path, episodes=smoke_episodes["robot"],
                                    episodes_per_shard=3, progress=False)  # fmt: skip
    assert result.shards_skipped_as_finished == [0, 1, 2, 3] and result.shards_done == [4, 5, 6, 7, 8]
    finalize_shard_set(spec, smoke_tokenizers, tmp_path, num_episodes=25, episodes_per_shard=3)
    assert shard_bytes(root) == shard_bytes(clean_run)  # no episode lost, duplicated or changed
    assert not list(root.glob(".*tmp*"))
    ids = [e.episode_id for e in ShardSet.open(root)]
    assert ids == [f"bridge_widowx/{i}" for i in range(25)]


def test_ranks_split_the_shards(clean_run, smoke_specs, smoke_episodes, smoke_tokenizers, tmp_path):
    """Two simulated ranks write disjoint shards that together equal the single-process run, byte for byte."""
    spec = smoke_specs["robot"]
    done = []
    for rank in (1, 0):
        r = pretokenize_embodiment(spec, smoke_tokenizers, tmp_path, episodes=smoke_episodes["robot"], rank=rank,
                                   world_size=2, episodes_per_shard=3, progress=False)  # fmt: skip
        done.append(set(r.shards_done))
    assert done == [{1, 3, 5, 7}, {0, 2, 4, 6, 8}]
    finalize_shard_set(spec, smoke_tokenizers, tmp_path, num_episodes=25, episodes_per_shard=3)
    assert shard_bytes(tmp_path / "robot") == shard_bytes(clean_run)


def test_resume_with_another_setup_is_refused(
    clean_run, smoke_specs, smoke_episodes, smoke_tokenizers, tmp_path
):
    import shutil

    shutil.copytree(clean_run, tmp_path / "robot")
    other = dataclasses.replace(smoke_specs["robot"], keyframe_stride_s=0.4)  # 2-step stride: other samples
    with pytest.raises(ShardFormatError, match="different setup"):
        pretokenize_embodiment(other, smoke_tokenizers, tmp_path, episodes=smoke_episodes["robot"],
                               episodes_per_shard=3, progress=False)  # fmt: skip


def test_norm_stats_are_computed_once_and_checked(smoke_specs, smoke_episodes, smoke_tokenizers, tmp_path):
    spec = dataclasses.replace(smoke_specs["human"], norm_stats=str(tmp_path / "stats" / "human.json"))
    pretokenize_embodiment(spec, smoke_tokenizers, tmp_path, episodes=smoke_episodes["human"], progress=False)
    stats = json.loads(Path(spec.norm_stats).read_text())
    assert stats["count"] == 621 and len(stats["q01"]) == 60  # every step of the recording, 60 coordinates
    assert json.loads((tmp_path / "human" / "norm_stats.json").read_text()) == stats
    # The same motion in millimetres instead of metres: the tokenizer's normalization cannot fit it.
    mm = [e.with_(actions=e.actions * 1000) for e in smoke_episodes["human"]]
    with pytest.raises(ValueError, match="normalization does not fit"):
        pretokenize_embodiment(dataclasses.replace(spec, norm_stats=None), smoke_tokenizers, tmp_path / "mm",
                               episodes=mm, progress=False)  # fmt: skip


def test_a_saved_baseline_tokenizer_pretokenizes(smoke, smoke_specs, smoke_episodes, tmp_path):
    """``load_tokenizers`` reads a saved action tokenizer of any kind: a binning one (a member per embodiment) loads
    from its folder and pretokenizes the human set (no camera views, so no VQ model) under its own content hash."""
    datasets = [
        EmbodimentData(n, [e.actions for e in smoke_episodes[n]], smoke_specs[n].layout)
        for n in ("robot", "human")
    ]
    binning = fit_action_tokenizer("binning", datasets, chunk_len={"robot": 5, "human": 30})
    binning.save_pretrained(tmp_path / "binning")
    tok = load_tokenizers(tmp_path / "binning", smoke.text_tokenizer, None, device="cpu")
    assert type(tok.action) is type(binning) and tok.action.content_hash == binning.content_hash

    spec, episodes = smoke_specs["human"], smoke_episodes["human"]
    metas = pretokenize([spec], tok, tmp_path / "out", episodes={"human": episodes}, episodes_per_shard=3,
                        progress=False)  # fmt: skip
    meta = metas["human"]
    assert (meta["action_tokenizer_hash"], meta["action_vocab_size"]) == (binning.content_hash, 256)
    assert meta["vq_codebook_size"] is None and meta["counts"]["episodes"] == 7 and len(meta["shards"]) == 3
    written = list(ShardSet.open(tmp_path / "out" / "human", expect_content_hash=binning.content_hash))
    assert [r.episode_id for r in written] == [e.episode_id for e in episodes]
    h = spec.chunk_steps
    for ep, rec in zip(episodes, written):
        chunks = np.stack([ep.actions[t : t + h] for t in spec.keyframe_starts(len(ep))])
        ids = [f.action_ids.tolist() for f in rec.frames]
        assert ids == binning.encode(chunks, embodiment="human")
        assert all(len(p) == h * spec.layout.dim for p in ids)  # binning: one token per value
        np.testing.assert_array_equal(rec.actions, chunks.astype(np.float32))
        decoded = binning.decode(ids, h, embodiment="human")
        assert np.abs(decoded - chunks).mean() < 1e-3  # metres: 256 bins over keypoint ranges of a few cm


def test_spec_file_and_conversions(tmp_path):
    specs = load_embodiment_specs(SMOKE_DATA_DIR / "embodiments.yaml")
    robot, human = specs["robot"], specs["human"]
    assert (robot.chunk_steps, robot.keyframe_stride_steps, robot.keyframe_starts(10)) == (5, 5, [0, 5])
    assert (human.chunk_steps, human.keyframe_starts(81)) == (30, [0, 30])
    assert Path(robot.source.options["frames_path"]).is_file()  # relative paths resolve against the YAML
    assert [len(e) for e in read_spec_episodes(human)] == [90] * 6 + [81]
    assert EmbodimentSpec.from_dict(robot.to_dict()) == robot  # what meta.json records loads back
    bad = robot.to_dict() | {"chunk_s": 0.3}  # 1.5 steps at 5 Hz
    with pytest.raises(ValueError, match="not a whole number"):
        EmbodimentSpec.from_dict(bad)
    with pytest.raises(ValueError, match="unknown keys"):
        EmbodimentSpec.from_dict(robot.to_dict() | {"fsp": 5})

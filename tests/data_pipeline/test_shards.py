"""Shard round trip on the real smoke data: what pretokenization wrote is what the readers give back."""

import io
import json
import shutil

import numpy as np
import pytest
import webdataset as wds

from omnisat_train.core.records import CONTENT_HASH_KEY, FrameTokens, TokenizedEpisode
from omnisat_train.data.shard_format import ShardFormatError, decode_episode, encode_episode
from omnisat_train.data.shards import ShardReader, ShardSet, read_shard, write_shard
from omnisat_train.data.tokenization import tokenize_episodes


def assert_same_episode(a: TokenizedEpisode, b: TokenizedEpisode) -> None:
    assert (a.episode_id, a.embodiment, a.meta) == (b.episode_id, b.embodiment, b.meta)
    np.testing.assert_array_equal(a.instruction_ids, b.instruction_ids)
    assert b.instruction_ids.dtype == np.int32
    assert len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames):
        assert len(fa.views) == len(fb.views)
        for va, vb in zip(fa.views, fb.views):
            np.testing.assert_array_equal(va, vb)
            assert vb.dtype == np.int32
        np.testing.assert_array_equal(fa.action_ids, fb.action_ids)
        assert fb.action_ids.dtype == np.int32
    if a.actions is None:
        assert b.actions is None
    else:
        np.testing.assert_array_equal(a.actions, b.actions)


@pytest.mark.parametrize("name", ["robot", "human"])
def test_written_equals_read(smoke, smoke_specs, smoke_episodes, smoke_tokenizers, name):
    """Re-tokenize the raw bundled episodes in memory and compare with the shards of the smoke build."""
    spec = smoke_specs[name]
    expected = tokenize_episodes(smoke_episodes[name], spec, smoke_tokenizers)
    shard_set = ShardSet.open(smoke.shards / name, expect_content_hash=smoke.action_tokenizer_hash)
    got = list(shard_set)
    assert [e.episode_id for e in got] == [e.episode_id for e in expected]
    for a, b in zip(expected, got):
        assert_same_episode(a, b)
    assert shard_set.num_samples == len(expected) == shard_set.meta["counts"]["episodes"]
    # Real content: Bridge has 2 keyframes of one 16x16 VQ view; the hand has 60-D chunks of 30 steps.
    first = got[0]
    assert first.meta[CONTENT_HASH_KEY] == smoke.action_tokenizer_hash
    if name == "robot":
        assert [v.shape for f in first.frames for v in f.views] == [(16, 16), (16, 16)]
        assert first.actions.shape == (2, 5, 7) and len(first.instruction_ids) > 0
    else:
        assert first.frames[0].views == [] and first.actions.shape == (3, 30, 60)


def test_shards_are_plain_webdataset(smoke):
    """webdataset's own reader sees the same samples, and ids are stored compactly (int16 when they fit)."""
    tar = sorted((smoke.shards / "robot").glob("shard-*.tar"))[0]
    samples = list(wds.WebDataset(str(tar), shardshuffle=False))
    ours = read_shard(tar)
    assert [json.loads(s["json"])["episode_id"] for s in samples] == [e.episode_id for e in ours]
    assert set(samples[0]) >= {
        "__key__",
        "json",
        "vq.npy",
        "action_ids.npy",
        "action_lengths.npy",
        "instruction.npy",
    }
    decoded = list(wds.WebDataset(str(tar), shardshuffle=False).decode())
    assert decoded[0]["vq.npy"].dtype == np.int16 and decoded[0]["vq.npy"].shape == (2, 1, 16, 16)
    assert_same_episode(
        ours[0], decode_episode({k: v for k, v in samples[0].items() if not k.startswith("__")})
    )


def test_large_ids_use_int32_and_round_trip(smoke, tmp_path):
    ep = read_shard(sorted((smoke.shards / "robot").glob("shard-*.tar"))[0])[0]
    big = TokenizedEpisode(
        ep.episode_id, ep.embodiment, ep.instruction_ids + 40000,
        [FrameTokens([v + 32768 for v in f.views], f.action_ids + 70000) for f in ep.frames], ep.actions, ep.meta,
    )  # fmt: skip
    sample = encode_episode(big, "e000000001")
    assert np.load(io.BytesIO(sample["vq.npy"])).dtype == np.int32
    write_shard(tmp_path / "s.tar", [("e000000001", big)])
    assert_same_episode(big, read_shard(tmp_path / "s.tar")[0])


def test_bad_records_are_refused(smoke):
    ep = read_shard(sorted((smoke.shards / "robot").glob("shard-*.tar"))[0])[0]
    with pytest.raises(ValueError, match=r"contain no '\.'"):
        encode_episode(ep, "bridge.0")
    ragged = TokenizedEpisode(ep.episode_id, ep.embodiment, ep.instruction_ids,
                              [ep.frames[0], FrameTokens([], ep.frames[1].action_ids)])  # fmt: skip
    with pytest.raises(ValueError, match="different numbers of camera views"):
        encode_episode(ragged, "e1")
    negative = TokenizedEpisode(ep.episode_id, ep.embodiment, [-1], ep.frames)
    with pytest.raises(ValueError, match="negative id"):
        encode_episode(negative, "e1")


def test_shard_set_checks(smoke, tmp_path):
    with pytest.raises(ShardFormatError, match="re-run pretokenization"):
        ShardSet.open(smoke.shards / "robot", expect_content_hash="0" * 64)
    with pytest.raises(ShardFormatError, match="expected 'human'"):
        ShardSet.open(smoke.shards / "robot", expect_embodiment="human")
    with pytest.raises(ShardFormatError, match=r"no meta\.json"):
        ShardSet.open(tmp_path)
    # A tar cut inside a member, or cleanly between samples, is reported, never read as fewer samples.
    shutil.copytree(smoke.shards / "robot", tmp_path / "robot")
    tar = tmp_path / "robot" / "shard-000000.tar"
    reader = ShardReader(tar)
    data, (_, members) = tar.read_bytes(), reader.index[2]
    cut_between = min(offset for offset, _ in members.values()) - 512  # before sample 2's first header
    tar.write_bytes(data[:cut_between])
    with pytest.raises(ShardFormatError, match=r"2 samples, its journal shard-000000\.json lists 4"):
        list(ShardSet.open(tmp_path / "robot"))
    tar.write_bytes(data[: cut_between + 700])
    with pytest.raises(ShardFormatError, match="truncated inside member"):
        list(ShardReader(tar))

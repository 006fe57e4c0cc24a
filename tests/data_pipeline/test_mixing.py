"""Mixing over the real smoke shards: 4:1 ratios overall and per rank, disjoint consumers, exact resume."""

import json
from collections import Counter
from itertools import islice

import numpy as np
import pytest

from omnisat_train.core.packing import PackingCollator
from omnisat_train.data.loader import MixtureLoader, Packing
from omnisat_train.data.mixing import Mixture, MixtureSource, MixtureStream, load_mixture
from omnisat_train.data.shard_format import ShardFormatError
from omnisat_train.smoke.build import smoke_sample_builder

MIX = load_mixture("cpu_smoke")


def three_sigma(p: float, n: int) -> float:
    return 3 * np.sqrt(p * (1 - p) / n)


def test_mixture_tables_load_by_name():
    paper = load_mixture("robot_human_4to1")
    assert paper.target_ratios() == pytest.approx({"robot": 0.8, "human": 0.2})
    assert MIX.target_ratios() == pytest.approx({"robot": 0.8, "human": 0.2})
    assert [s.shards for s in MIX.sources] == ["robot/shard-*.tar", "human/shard-*.tar"]
    with pytest.raises(FileNotFoundError, match=r"bundled mixtures: .*cpu_smoke.*or pass the path"):
        load_mixture("no_such_mixture")
    with pytest.raises(ValueError, match="weight must be a positive number"):
        MixtureSource("robot", "robot/*.tar", -1)


def test_ratio_is_4_to_1_overall_and_per_rank(smoke):
    n = 4000
    stream = MixtureStream(MIX, smoke.shards)
    share = sum(d.episode.embodiment == "robot" for d in islice(stream, n)) / n
    assert abs(share - 0.8) < three_sigma(0.8, n)
    assert stream.realized_ratios()["robot"] == pytest.approx(share)
    for rank in range(2):  # 2 ranks x 2 dataloader workers = 4 consumers; each rank's draws are 4:1 too
        loader = MixtureLoader(MIX, smoke.shards, rank=rank, world_size=2, num_workers=0, batch_size=40)
        for _ in islice(loader, 50):
            pass
        assert sum(loader.samples.values()) == 2000
        assert abs(loader.realized_ratios()["robot"] - 0.8) < three_sigma(0.8, 2000)
        assert loader.metrics()["data/target/robot"] == pytest.approx(0.8)


def test_consumers_are_disjoint_and_cover_every_epoch(smoke):
    """4 consumers (2 ranks x 2 workers): no (source, epoch, sample) is drawn twice; epoch 0 is drawn in full."""
    draws = [
        list(islice(MixtureStream(MIX, smoke.shards, consumer=c, num_consumers=4), 300)) for c in range(4)
    ]
    seen = Counter((d.source, d.epoch, d.index) for ds in draws for d in ds)
    assert max(seen.values()) == 1
    for source, size in ((0, 25), (1, 7)):
        assert {i for (s, e, i) in seen if s == source and e == 0} == set(range(size))


def test_dataloader_workers_play_their_consumers(smoke):
    """With 2 real DataLoader workers, batch i of rank r is batch i // 2 of consumer 2r + i % 2."""
    loader = MixtureLoader(MIX, smoke.shards, rank=1, world_size=2, num_workers=2, batch_size=3)
    got = [[e.episode_id for e in batch] for batch in islice(loader, 8)]
    streams = [MixtureStream(MIX, smoke.shards, consumer=2 + w, num_consumers=4) for w in range(2)]
    want = [[next(streams[i % 2]).episode.episode_id for _ in range(3)] for i in range(8)]
    assert got == want


def test_stream_resume_is_exact(smoke):
    a = MixtureStream(MIX, smoke.shards, consumer=1, num_consumers=3, seed=7)
    list(islice(a, 137))
    state = json.loads(json.dumps(a.state_dict()))
    b = MixtureStream(MIX, smoke.shards, consumer=1, num_consumers=3, seed=7)
    b.load_state_dict(state)
    assert [(d.source, d.index) for d in islice(a, 60)] == [(d.source, d.index) for d in islice(b, 60)]
    with pytest.raises(ValueError, match="seed was 7, is 8"):
        MixtureStream(MIX, smoke.shards, consumer=1, num_consumers=3, seed=8).load_state_dict(state)


@pytest.mark.parametrize("workers", [0, 2])
def test_packed_loader_resume_is_exact(smoke, workers):
    """State after k packed batches -> fresh loader -> the next batches are identical (ids, positions, lengths)."""
    text, builder = smoke_sample_builder(smoke, max_length=2048)
    collate = PackingCollator(2048, text.pad_token_id, attn_implementation="flash_attention_2")
    packing = Packing(
        build=builder.build, collate=collate, seq_len=2048, rows_per_batch=2, episodes_per_round=24
    )

    def make():
        return MixtureLoader(MIX, smoke.shards, num_workers=workers, packing=packing,
                             expect_content_hash=smoke.action_tokenizer_hash)  # fmt: skip

    a = make()
    it = iter(a)
    for _ in range(7):  # 7 batches of 2 rows: the state lands inside a round
        next(it)
    state = json.loads(json.dumps(a.state_dict()))
    want = [next(it) for _ in range(6)]
    b = make()
    b.load_state_dict(state)
    got = list(islice(b, 6))
    for x, y in zip(want, got):
        assert x.seq_lens == y.seq_lens
        assert (x.input_ids == y.input_ids).all() and (x.position_ids == y.position_ids).all()
        assert (x.embodiment_id == y.embodiment_id).all()
    assert 0.8 < got[0].efficiency <= 1.0
    with pytest.raises(ValueError, match="roles was"):
        MixtureLoader(MIX, smoke.shards, num_workers=3, packing=packing).load_state_dict(state)


def test_refuses_shards_of_another_tokenizer(smoke, tmp_path):
    with pytest.raises(ShardFormatError, match="re-run pretokenization"):
        MixtureStream(MIX, smoke.shards, expect_content_hash="f" * 64)
    missing = Mixture("m", (MixtureSource("robot", "robot/nothing-*.tar", 1),))
    with pytest.raises(FileNotFoundError, match="no shard matches"):
        MixtureStream(missing, smoke.shards)
    wrong = Mixture("m", (MixtureSource("human", "robot/shard-*.tar", 1),))
    with pytest.raises(ShardFormatError, match="expected 'human'"):
        MixtureStream(wrong, smoke.shards)

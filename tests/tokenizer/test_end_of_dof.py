"""The end-of-DoF symbol (``OmniSATConfig.end_of_dof``): the same codes in fewer BPE symbols, read back exactly by the
decode, the grammar and the constrained generation's automaton; malformed packets still flagged, never silent."""

import dataclasses

import numpy as np
import pytest
import torch

from omnisat_train.tokenizer.config import GroupConfig, OmniSATConfig, preset
from omnisat_train.tokenizer.grammar import PacketGrammar
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer
from omnisat_train.tokenizer.stream import CodeStream, symbol_offsets


def _cfg(end_of_dof: bool) -> OmniSATConfig:
    tiny = preset("tiny")
    klt = GroupConfig(512, 3, num_ctrl=10, scalar_step=0.05, klt_space="trajectory")
    groups = {"position": klt, "rotation": klt, "gripper": tiny.groups["gripper"]}
    return dataclasses.replace(tiny, groups=groups, bpe_vocab_size=2048, end_of_dof=end_of_dof)


@pytest.fixture(scope="module")
def pair(panda_episodes):
    """The same fit with and without the end-of-DoF symbol (same data, config and seed: the same quantizers)."""
    fit = lambda e: OmniSATTokenizer.fit(  # noqa: E731
        panda_episodes, ActionLayout.single_arm(7), _cfg(e), embodiment="panda", progress=False
    )
    return fit(True), fit(False)


def test_same_codes_fewer_symbols_identical_decode(pair, panda_chunks):
    eod, plain = pair
    codes = eod.encode_codes(panda_chunks, "panda")
    np.testing.assert_array_equal(codes, plain.encode_codes(panda_chunks, "panda"))
    sym = eod.codes_to_symbols(codes, "panda")
    n_eod, n_plain = (sym >= 0).sum(1), np.full(len(codes), plain.codes_per_chunk("panda"))
    assert (n_eod <= n_plain).all() and n_eod.mean() < 0.8 * n_plain.mean(), (n_eod.mean(), n_plain.mean())
    assert (sym == eod.alphabet_size - 1).any() and eod.alphabet_size == plain.alphabet_size + 1
    ids = eod.encode(panda_chunks, "panda")
    np.testing.assert_array_equal(eod.decode(ids, 30, "panda"), plain.decode(plain.encode(panda_chunks, "panda"), 30, "panda"))
    # Every real packet fits the grammar; the packet is no longer than the spelled-out stream.
    g = eod.packet_grammar("panda")
    assert all(g.check(i) for i in ids) and max(map(len, ids)) <= g.length


def test_stream_symbols_round_trip_every_run_shape():
    """Random codes with zero runs of every length (none, some, a whole DoF) read back to the same codes."""
    cfg = _cfg(True)
    layout = ActionLayout.single_arm(7)
    offsets, alphabet = symbol_offsets(list(layout.groups), cfg)
    stream = CodeStream(layout, cfg, offsets, alphabet)
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 512, size=(400, stream.length))
    for start, n, zero in stream.runs:
        if zero is None:
            codes[:, start : start + n] = rng.integers(0, 64, size=(400, n))  # the gripper's 64 codes
            continue
        tail = rng.integers(0, n + 1, size=400)  # zero run length: 0 .. the whole DoF
        codes[:, start : start + n] = np.where(np.arange(n)[None] >= n - tail[:, None], 256, codes[:, start : start + n])
    sym = stream.symbols(codes)
    lengths = (sym >= 0).sum(1)
    same, places = stream.symbols_and_places(codes)
    np.testing.assert_array_equal(same, sym)
    for row in range(0, 400, 37):  # the same rows spelled out one DoF at a time
        expected, where = [], []
        for start, n, zero in stream.runs:
            dof = list(codes[row, start : start + n] + stream.lo[start : start + n])
            while zero is not None and dof and dof[-1] == zero:
                dof.pop()
            expected += dof + ([stream.eod] if len(dof) < n else [])
            # Each symbol's stream position; an end-of-DoF symbol stands at the first position it replaces.
            where += list(range(start, start + len(dof) + (len(dof) < n)))
        assert sym[row, : lengths[row]].tolist() == expected
        assert places[row, : lengths[row]].tolist() == where
    assert (places[sym < 0] == -1).all()
    assert (sym[np.arange(stream.length)[None] >= lengths[:, None]] == -1).all()  # symbols first, then -1
    back, repairs = stream.to_codes(sym[sym >= 0], lengths, np.zeros(400, dtype=np.int64))
    np.testing.assert_array_equal(back, codes)
    assert repairs == [""] * 400


def test_malformed_packets_are_flagged(pair, panda_chunks):
    eod, _ = pair
    ids = eod.encode(panda_chunks[:4], "panda")
    bad = [ids[0][:-2], ids[1] + ids[1][:3], [eod.bpe.vocab_size - 1] * 3, ids[3]]
    res = eod.decode(bad, 30, "panda", strict=False)
    assert res.valid.tolist() == [False, False, False, True]
    assert "missing" in res.repairs[0] and "extra" in res.repairs[1]
    with pytest.raises(ValueError, match="malformed"):
        eod.decode(bad[:1], 30, "panda")


def test_end_of_dof_jumps_to_the_end_of_its_dof():
    # Two DoFs of 3 positions (symbols [0, 4)), both may end early; end-of-DoF symbol 4.
    lo, hi = np.zeros(6, dtype=np.int64), np.full(6, 4)
    run_end = np.array([3, 3, 3, 6, 6, 6])
    tokens = [np.array([s]) for s in range(5)] + [np.array([1, 4]), np.array([4, 2]), np.array([4, 4])]
    g = PacketGrammar.from_tokens(tokens, lo, hi, end_of_run=4, run_end=run_end)
    assert g.next_position[0, 4] == 3 and g.next_position[2, 4] == 3 and g.next_position[4, 4] == 6
    assert g.next_position[0, 5] == 3 and g.next_position[0, 6] == 4 and g.next_position[0, 7] == 6
    assert g.next_position[6].tolist() == [-1] * 8  # a full packet takes nothing more
    assert g.check([4, 4]) and g.check([5, 1, 2, 3]) and g.check([7]) and not g.check([4]) and not g.check([4, 4, 0])
    # Where no DoF may end early the symbol does not fit.
    plain = PacketGrammar.from_tokens(tokens, lo, hi, end_of_run=4, run_end=np.full(6, -1))
    assert not plain.allowed[:, 4].any() and not plain.allowed[:, 5:].any()


def test_processor_reads_the_automaton_incrementally(pair, panda_chunks):
    """The generation's constraint after each id (advanced call by call) equals reading the packet from scratch,
    and a real packet, read id by id, only ever has its next id allowed."""
    from omnisat_train.core.generation import ActionPacketLogitsProcessor
    from omnisat_train.core.vocab import ActionVocab

    eod, _ = pair
    v = eod.vocab_size
    vocab = ActionVocab(first_id=10, size=v, action_start_id=10 + v, action_end_id=11 + v, embodiments=("panda",),
                        embodiment_tag_ids=(12 + v,), content_hash=eod.content_hash, vocab_size=16 + v)  # fmt: skip
    g = eod.packet_grammar("panda")
    packet = eod.encode(panda_chunks[:1], "panda")[0]
    ids = [3, vocab.action_start_id]
    live = ActionPacketLogitsProcessor(vocab, grammar=g)
    for i in [*packet, None]:
        x = torch.tensor([ids])
        out = live(x, torch.zeros(1, vocab.vocab_size))
        fresh = ActionPacketLogitsProcessor(vocab, grammar=g)(x, torch.zeros(1, vocab.vocab_size))
        assert torch.equal(out, fresh)
        if i is None:  # complete: only the end
            assert (~torch.isinf(out[0])).nonzero().flatten().tolist() == [vocab.action_end_id]
        else:
            assert not torch.isinf(out[0, vocab.first_id + i]) and torch.isinf(out[0, vocab.action_end_id])
            ids.append(vocab.first_id + i)


def test_level_major_refuses_it_and_old_files_load_without_it():
    with pytest.raises(ValueError, match="end_of_dof needs order='dof_major'"):
        OmniSATConfig(order="level_major")
    assert OmniSATConfig(order="level_major", end_of_dof=False).order == "level_major"
    d = OmniSATConfig().to_dict()
    assert d["end_of_dof"] is True
    del d["end_of_dof"]  # a file saved before the field existed
    assert OmniSATConfig.from_dict(d).end_of_dof is False
    assert preset("paper").end_of_dof is False

"""Proprioceptive state as tokens: quantizer, state tokens vs digits, sample layout, prompt, the shard round trip."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from omnisat_train.core.records import TokenType
from omnisat_train.core.sequence import SampleBuilder, SampleConfig
from omnisat_train.core.state import (
    STATE_TOKEN,
    StateJitter,
    StateQuantizer,
    add_state_tokens,
    init_state_embeddings,
    state_token_count,
    state_token_lookup,
)
from omnisat_train.core.vision import ImageLayout
from omnisat_train.core.vocab import add_action_tokens
from omnisat_train.data.shard_format import decode_episode, encode_episode

from .conftest import CODEBOOK, tiny_emu3


def test_quantizer_bins_clip_and_round_trip():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(5000, 3)) * [1.0, 10.0, 0.0] + [0.0, 5.0, 2.0]  # last dim constant
    q = StateQuantizer.fit(states, bins=64)
    b = q.quantize(states)
    assert b.min() == 0 and b.max() == 63 and b.dtype == np.int64
    # Inside the robust range, the bin centre is within half a bin of the value.
    width = (np.asarray(q.high) - np.asarray(q.low)) / 64
    inside = (states > q.low) & (states < q.high)
    err = np.abs(q.dequantize(b) - states)
    assert (err[inside] <= (width / 2 + 1e-6)[None].repeat(len(states), 0)[inside]).all()
    assert q.quantize(np.array([1e9, -1e9, 2.0])).tolist() == [63, 0, 32]  # clipped; constant dim in the middle
    assert StateQuantizer.from_dict(q.to_dict()) == q
    assert q.text([0.0, 5.0, 2.0]).count(" ") == 2


def test_quantizer_refuses_bad_input():
    q = StateQuantizer((0.0, 0.0), (1.0, 1.0), 8)
    with pytest.raises(ValueError, match="expected 2"):
        q.quantize(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        q.quantize(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="low < high"):
        StateQuantizer((0.0,), (0.0,))
    with pytest.raises(ValueError, match="format_version"):
        StateQuantizer.from_dict({"low": [0], "high": [1], "bins": 4})


def test_state_sits_between_views_and_packet_and_is_never_a_target(text_tokenizer, action_tokenizer,
                                                                    bridge_episodes):  # fmt: skip
    vocab = add_action_tokens(tiny_emu3(len(text_tokenizer)), action_tokenizer, text_tokenizer)
    layout = ImageLayout.from_tokenizer(text_tokenizer, codebook_size=CODEBOOK)
    builder = SampleBuilder(vocab, layout, SampleConfig(bos_id=text_tokenizer.bos_token_id))
    ep = bridge_episodes[0]
    q = StateQuantizer((-1.0, -1.0), (1.0, 1.0), 256)
    states = [np.array([0.1 * i, -0.2 * i]) for i in range(len(ep.frames))]
    texts = [q.text(x) for x in states]
    ids = q.token_ids(text_tokenizer, states)  # no state tokens in this tokenizer: the digits
    frames = [dataclasses.replace(f, state_ids=np.asarray(s, np.int32)) for f, s in zip(ep.frames, ids)]
    ep_state = dataclasses.replace(ep, frames=frames)
    (plain,) = builder.build(ep)
    (s,) = builder.build(ep_state)
    assert len(s) == len(plain) + sum(len(x) for x in ids)
    # Just before every <|action start|> come that frame's state ids, typed as text, no target.
    starts = np.flatnonzero(s.input_ids == vocab.action_start_id)
    for k, start in enumerate(starts):
        n = len(ids[k])
        assert s.input_ids[start - n : start].tolist() == ids[k]
        assert (s.token_type[start - n : start] == TokenType.TEXT).all()
        assert not s.vis_target[start - n : start].any() and not s.act_target[start - n : start].any()
    assert text_tokenizer.decode(ids[1]).replace(" ", "") == texts[1].replace(" ", "")
    # The inference prompt is the training sample cut at the packet's start.
    prompt = builder.prompt(ep.instruction_ids, "bridge", frames[1].views, history=frames[:1],
                            state_ids=frames[1].state_ids)  # fmt: skip
    np.testing.assert_array_equal(prompt, s.input_ids[: starts[1] + 1])
    # Shards keep the state ids.
    back = decode_episode({k: v for k, v in encode_episode(ep_state, "e0").items() if k != "__key__"})
    assert [f.state_ids.tolist() for f in back.frames] == ids
    assert all(f.state_ids is None for f in decode_episode(
        {k: v for k, v in encode_episode(ep, "e0").items() if k != "__key__"}).frames)  # fmt: skip


def test_state_tokens_one_id_per_dimension_ordered_rows(text_tokenizer):
    tok = copy.deepcopy(text_tokenizer)
    q = StateQuantizer((-1.0, 0.0, 0.0), (1.0, 1.0, 10.0), 16)
    assert state_token_lookup(tok, 16) is None and state_token_count(tok) == 0
    n = len(tok)
    add_state_tokens(tok, 16)
    add_state_tokens(tok, 16)  # idempotent
    assert len(tok) == n + 16 and state_token_count(tok) == 16
    lookup = state_token_lookup(tok, 16)
    assert lookup.tolist() == list(range(n, n + 16))
    states = [np.array([-1.0, 0.5, 9.99]), np.array([0.99, 0.0, 5.0])]
    ids = q.token_ids(tok, states)
    assert ids == [lookup[q.quantize(s)].tolist() for s in states] and all(len(x) == 3 for x in ids)
    # The ids are what the tokenizer itself makes of the token strings (serving and shards agree with it).
    assert tok("".join(STATE_TOKEN.format(b) for b in q.quantize(states[0])), add_special_tokens=False)[
        "input_ids"] == ids[0]  # fmt: skip
    with pytest.raises(ValueError, match="16 state tokens, the state quantizer has 8 bins"):
        StateQuantizer((0.0,), (1.0,), 8).token_ids(tok, [np.zeros(1)])
    with pytest.raises(ValueError, match="holds 16 state tokens, the state quantizer has 12"):
        state_token_lookup(tok, 12)
    # A random decoder's state rows start on a line: each bin between its neighbours, the ends far apart.
    model = tiny_emu3(len(tok))
    other = model.get_input_embeddings().weight[:n].clone()
    assert init_state_embeddings(model, tok, seed=0)
    w = model.get_input_embeddings().weight.detach()
    rows = w[lookup]
    step = rows[1:] - rows[:-1]
    assert float((step - step[0]).abs().max()) < 1e-5 and float(step[0].norm()) > 0
    assert float(rows[0].std()) == pytest.approx(float(other.std()), rel=0.3)
    assert (w[:n] == other).all()  # nothing else moved
    assert not init_state_embeddings(tiny_emu3(len(text_tokenizer)), text_tokenizer)


def test_state_jitter_moves_only_state_tokens_within_the_shift(text_tokenizer):
    import torch

    tok = copy.deepcopy(text_tokenizer)
    add_state_tokens(tok, 16)
    lookup = state_token_lookup(tok, 16)
    jitter = StateJitter.for_tokenizer(tok, 3)
    bins = torch.tensor([0, 15, 7, 1, 14] * 400)
    other = torch.tensor([5, 9, int(lookup.max()) + 1, int(lookup.min()) - 1, 0] * 400)  # text ids, around the range
    ids = torch.stack([torch.as_tensor(lookup)[bins], other])
    before = ids.clone()
    torch.manual_seed(0)
    out = jitter(ids)
    assert (ids == before).all() and out.dtype == ids.dtype  # the input is not modified
    assert (out[1] == other).all()  # nothing but state tokens moves
    moved = torch.as_tensor(np.searchsorted(lookup, out[0].numpy()))
    assert (torch.as_tensor(lookup)[moved] == out[0]).all()  # still a state token
    shift = moved - bins
    assert int(shift.abs().max()) == 3 and set(shift[bins == 7].tolist()) == set(range(-3, 4))
    assert int(moved.min()) == 0 and int(moved.max()) == 15  # clipped at the end bins, never beyond
    assert (moved[bins == 0] <= 3).all() and (moved[bins == 15] >= 12).all()
    assert abs(float(shift[bins == 7].float().mean())) < 0.3  # unbiased inside the range
    torch.manual_seed(0)
    assert (jitter(ids) == out).all()  # torch's generator drives it: a restored RNG state repeats it
    with pytest.raises(ValueError, match="needs state tokens"):
        StateJitter.for_tokenizer(text_tokenizer, 3)
    with pytest.raises(ValueError, match="max_shift must be >= 1"):
        StateJitter(lookup, 0)

"""Constrained packet decoding and predict_actions on tiny Emu3 / Qwen2 with the real OmniSAT tokenizer."""

import numpy as np
import pytest
import torch

from omnisat_train.core.generation import ActionPacketLogitsProcessor, predict_actions
from omnisat_train.core.vocab import ActionVocabMismatchError, add_action_tokens

from .conftest import HORIZON, tiny_emu3, tiny_qwen2


@pytest.fixture
def vocab(text_tokenizer, action_tokenizer):
    return add_action_tokens(tiny_emu3(len(text_tokenizer)), action_tokenizer)


def test_processor_constrains_inside_packets_only(vocab):
    proc = ActionPacketLogitsProcessor(vocab)
    ids = torch.tensor(
        [
            [5, vocab.action_start_id, vocab.first_id + 3],  # inside a packet
            [5, vocab.action_start_id, vocab.action_end_id],  # packet closed
            [5, 6, 7],  # no packet
        ]
    )
    scores = torch.randn(3, vocab.vocab_size)
    out = proc(ids, scores.clone())
    allowed = torch.zeros(vocab.vocab_size, dtype=torch.bool)
    allowed[vocab.first_id : vocab.first_id + vocab.size] = True
    allowed[vocab.action_end_id] = True
    assert torch.isinf(out[0, ~allowed]).all() and torch.equal(out[0, allowed], scores[0, allowed])
    assert torch.equal(out[1:], scores[1:])
    # With a packet limit the end token is forced once the packet is full.
    forced = ActionPacketLogitsProcessor(vocab, max_packet_tokens=1)(ids, scores.clone())
    assert forced[0].argmax() == vocab.action_end_id and torch.isinf(forced[0]).sum() == vocab.vocab_size - 1


@pytest.mark.parametrize("make", [tiny_emu3, tiny_qwen2])
def test_predict_actions_decodes_a_chunk(make, text_tokenizer, action_tokenizer):
    model = make(len(text_tokenizer))
    vocab = add_action_tokens(model, action_tokenizer)
    prompt = np.array([2, 5, 7, vocab.embodiment_tag_id("bridge")])  # <|action start|> is appended
    pred = predict_actions(model, prompt, vocab, action_tokenizer, "bridge", HORIZON, max_new_tokens=24)
    assert pred.actions.shape == (1, HORIZON, 7) and pred.actions.dtype == np.float32
    assert np.isfinite(pred.actions).all() and pred.valid.shape == (1,)
    ids = pred.action_ids[0]
    assert 0 < len(ids) <= 24 and all(0 <= i < vocab.size for i in ids)  # only action ids were generated
    if not pred.valid[0]:
        assert pred.repairs[0]  # a random model's packet is flagged, never silently passed off
    # A batch of two prompts, greedy: identical prompts give identical packets.
    both = predict_actions(
        model, np.stack([prompt, prompt]), vocab, action_tokenizer, "bridge", HORIZON, max_new_tokens=24
    )
    assert both.actions.shape == (2, HORIZON, 7) and both.action_ids[0] == both.action_ids[1] == ids


def test_well_formed_packets_are_valid_and_open_ones_are_not(vocab, action_tokenizer, bridge):
    """A model that emits a known packet: ``generate`` driven by a fixed id script (the real tokenizer decodes it)."""
    chunk = bridge["actions"][4][:HORIZON]
    script = [vocab.first_id + i for i in action_tokenizer.encode(chunk[None], "bridge")[0]]

    class Scripted(
        torch.nn.Module
    ):  # a causal LM whose next token is the next id of `script`, then <|action end|>
        def __init__(self, end: bool):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            self.end = end

        def generate(self, input_ids, max_new_tokens, **kw):
            proc = kw["logits_processor"][0]
            out = input_ids
            for step in range(max_new_tokens):
                scores = torch.zeros(len(out), vocab.vocab_size)
                nxt = script[step] if step < len(script) else (vocab.action_end_id if self.end else script[0])
                scores[:, nxt] = 1.0
                tok = proc(out, scores).argmax(-1, keepdim=True)
                out = torch.cat([out, tok], dim=1)
                if (tok == kw["eos_token_id"]).all():
                    break
            return out

    good = predict_actions(Scripted(end=True), np.array([3]), vocab, action_tokenizer, "bridge", HORIZON)
    assert good.valid.tolist() == [True] and good.repairs == [""]
    expected = action_tokenizer.decode([[i - vocab.first_id for i in script]], HORIZON, "bridge")
    np.testing.assert_allclose(good.actions, expected, rtol=0, atol=1e-6)
    assert np.abs(good.actions[0] - chunk).max() < 0.1  # and it is the real chunk, up to tokenizer error

    n = len(script) + 3
    open_ = predict_actions(
        Scripted(end=False), np.array([3]), vocab, action_tokenizer, "bridge", HORIZON, max_new_tokens=n
    )
    assert open_.valid.tolist() == [False] and "no <|action end|>" in open_.repairs[0]


def test_predict_actions_checks_the_tokenizer(vocab, other_action_tokenizer):
    with pytest.raises(ActionVocabMismatchError):
        predict_actions(
            torch.nn.Linear(1, 1), np.array([3]), vocab, other_action_tokenizer, "bridge", HORIZON
        )


@pytest.mark.parametrize("make", [tiny_emu3, tiny_qwen2])
def test_structured_generation_gives_packets_that_decode_strictly(make, text_tokenizer, action_tokenizer):
    """A random (untrained) model's packets: unconstrained they are malformed; with the packet grammar every one is
    complete and well formed, closed exactly when the stream is full."""
    torch.manual_seed(0)
    model = make(len(text_tokenizer))
    vocab = add_action_tokens(model, action_tokenizer)
    prompts = np.stack([np.array([2, 5 + i, 7, vocab.embodiment_tag_id("bridge")]) for i in range(4)])
    grammar = action_tokenizer.packet_grammar("bridge")
    free = predict_actions(model, prompts, vocab, action_tokenizer, "bridge", HORIZON, max_new_tokens=64,
                           do_sample=True)  # fmt: skip
    pred = predict_actions(model, prompts, vocab, action_tokenizer, "bridge", HORIZON, max_new_tokens=64,
                           do_sample=True, structured=True)  # fmt: skip
    assert not free.valid.all()  # the random model does not produce the structure by itself
    assert pred.valid.all() and pred.repairs == ["", "", "", ""]
    assert all(grammar.check(ids) for ids in pred.action_ids)
    strict = action_tokenizer.decode(pred.action_ids, HORIZON, "bridge")  # raises on any malformed packet
    np.testing.assert_allclose(pred.actions, strict, rtol=0, atol=1e-6)


def test_processor_follows_the_grammar(vocab, action_tokenizer):
    g = action_tokenizer.packet_grammar("bridge")
    proc = ActionPacketLogitsProcessor(vocab, grammar=g)
    first = int(np.flatnonzero(g.allowed[0])[0])
    ids = torch.tensor([[5, vocab.action_start_id, vocab.first_id + first]])
    out = proc(ids, torch.zeros(1, vocab.vocab_size))
    p = int(g.next_position[0, first])
    ok = torch.zeros(vocab.vocab_size, dtype=torch.bool)
    ok[vocab.first_id : vocab.first_id + g.allowed.shape[1]] = torch.from_numpy(g.allowed[p])
    assert torch.equal(~torch.isinf(out[0]), ok)  # exactly the ids that fit position p; no end yet
    # A complete packet allows only <|action end|>.
    enc = action_tokenizer.encode(np.zeros((1, HORIZON, 7), np.float32), "bridge")[0]
    full = torch.tensor([[5, vocab.action_start_id, *[vocab.first_id + i for i in enc]]])
    out = proc(full, torch.zeros(1, vocab.vocab_size))
    assert (~torch.isinf(out[0])).nonzero().flatten().tolist() == [vocab.action_end_id]

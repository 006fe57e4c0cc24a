"""PacketGrammar on a hand-made vocabulary, and on the real OmniSAT tokenizer's packets."""

import numpy as np

from omnisat_train.tokenizer.grammar import PacketGrammar


def test_tokens_fit_where_their_symbols_fit():
    # Stream of 3 positions: position 0 takes symbols [0, 2), 1 takes [2, 4), 2 takes [0, 2).
    lo, hi = np.array([0, 2, 0]), np.array([2, 4, 2])
    tokens = [np.array([0]), np.array([1]), np.array([2]), np.array([3]), np.array([0, 2]), np.array([2, 1]),
              np.array([0, 2, 0]), np.array([1, 1])]  # fmt: skip
    g = PacketGrammar.from_tokens(tokens, lo, hi).shifted(0, 10)  # ids 8, 9: a padded id range
    allowed = {p: np.flatnonzero(g.allowed[p]).tolist() for p in range(4)}
    assert allowed == {0: [0, 1, 4, 6], 1: [2, 3, 5], 2: [0, 1], 3: []}  # ids 8, 9 (padding) never
    assert g.check([4, 0]) and g.check([6]) and g.check([0, 5])
    assert not g.check([4]) and not g.check([7]) and not g.check([0, 2, 0, 1]) and not g.check([9])
    shifted = g.shifted(5, 20)
    assert shifted.check([9, 5]) and not shifted.check([4, 0])


def test_real_packets_fit_the_omnisat_grammar(panda_tok, panda_chunks):
    g = panda_tok.packet_grammar("panda")
    assert g.length == panda_tok.codes_per_chunk("panda") and not g.allowed[g.length].any()
    assert all(g.check(ids) for ids in panda_tok.encode(panda_chunks, "panda"))
    assert g.allowed[:, : panda_tok.vocab_size].any(0).all()  # every id fits somewhere

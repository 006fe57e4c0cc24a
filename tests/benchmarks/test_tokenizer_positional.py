"""Round 9's place dictionaries (benchmarks/tokenizers/positional.py): the words per start place, the parse, the
escape and Tunstall's choice, on known rows; lossless on the bundled robosuite slice; the quick run's tables."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.tokenizers.levers import family_config
from benchmarks.tokenizers.positional import PlaceDictionary
from omnisat_train.tokenizer.fit import EmbodimentData, fit_tokenizer
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

REPO = Path(__file__).resolve().parents[2]


def _rows(*rows: list[int], width: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Rows of symbols (padded with -1) and their places: the symbol's index (no end-of-DoF jumps here)."""
    sym = np.full((len(rows), width), -1)
    for i, r in enumerate(rows):
        sym[i, : len(r)] = r
    place = np.where(sym >= 0, np.arange(width)[None], -1)
    return sym, place


def _spelled(d: PlaceDictionary, words: list[list[int]]) -> list[list[int]]:
    return [[s for w in row for s in d.spell(w)] for row in words]


def test_counted_words_depend_on_their_start_place():
    # "1 2" is frequent from place 0, never from place 1; "2 3" is frequent from place 1.
    train, place = _rows(*([[1, 2, 3, 0]] * 3 + [[0, 1, 2, 3]] * 1))
    d = PlaceDictionary.fit(train, place, alphabet=4, min_count=2, max_len=4)
    test, tp = _rows([1, 2, 3, 0], [0, 1, 2, 3], [1, 3, 3, 0])
    tokens, words = d.encode(test, tp)
    # Row 0: the whole row was seen 3 times from place 0: one word. Row 1: seen once, so no multi-symbol word
    # from place 0 (min count 2); from place 1 "1 2 3" was seen once too: four single symbols. Row 2: "1" then
    # "3" at place 1 (never seen there: an escape, two tokens), then "3 0" from place 2 (seen 3 times).
    assert tokens.tolist() == [1, 4, 4]
    assert _spelled(d, words) == [[1, 2, 3, 0], [0, 1, 2, 3], [1, 3, 3, 0]]
    assert words[2][1] == -1 - 3  # the escaped symbol
    # An id is a rank at its start place (the most frequent first): id 0 is "1" from place 0, "2" from place 1.
    first = {int(d.start[n]): d.spell(n) for n in range(d.words) if d.word[n] == 0}
    assert first[0] == [1] and first[1] == [2] and d.word.max() < d.vocab - 1


def test_tunstall_keeps_the_most_probable_strings():
    # Place 0: symbol 0 with p 0.75, 1 with 0.25; place 1: 0 with p 0.5, 1 with 0.5; the stream ends after 2.
    train, place = _rows([0, 0], [0, 1], [0, 0], [1, 1], width=2)
    nxt = np.array([[1, 1], [2, 2]])
    d = PlaceDictionary.fit_model(train, place, 2, nxt, vocab=4)  # three words per place, then the escape
    from_0 = sorted(tuple(d.spell(n)) for n in range(d.words) if d.start[n] == 0)
    # p("0") = .75, p("0 0") = p("0 1") = .375, p("1") = .25: the three best words from place 0.
    assert from_0 == [(0,), (0, 0), (0, 1)]
    tokens, words = d.encode(*_rows([0, 1], [1, 0], width=2))
    assert tokens.tolist() == [1, 3]  # "0 1" is one word; "1" at place 0 is not a word (escape), then "0"
    assert _spelled(d, words) == [[0, 1], [1, 0]]


@pytest.fixture(scope="module")
def robosuite_tokenizer() -> tuple[OmniSATTokenizer, np.ndarray]:
    """The default family at step 0.1 fitted on the bundled robosuite slice, and windows of one episode."""
    d = np.load(REPO / "tests" / "data" / "robosuite_human_demos" / "panda_osc_pose.npz")
    eps = np.split(d["action"], d["episode_ends"][:-1])
    tok = fit_tokenizer([EmbodimentData("panda", eps, ActionLayout.single_arm(7))], family_config(0.1),
                        OmniSATTokenizer, progress=False)  # fmt: skip
    return tok, np.stack([e[i : i + 30] for e in eps[:6] for i in range(0, len(e) - 30, 3)])


def test_the_fewest_token_parse_beats_the_greedy_one_where_a_long_word_starts_later():
    # Words "0", "0 1" from place 0; "1", "1 2", "1 2 3" from place 1; "2" from 2; "3" from 3.
    parent = np.array([-1, 0, -1, 2, 3, -1, -1])
    symbol = np.array([0, 1, 1, 2, 3, 2, 3])
    start = np.array([0, 0, 1, 1, 1, 2, 3])
    depth = np.array([1, 2, 1, 2, 3, 1, 1])
    d = PlaceDictionary.from_nodes(parent, symbol, start, -depth.astype(float), depth, alphabet=4, vocab=8)
    row = _rows([0, 1, 2, 3])
    greedy, gw = d.encode(*row)
    best, bw = d.encode(*row, optimal=True)
    assert greedy.tolist() == [3] and best.tolist() == [2]  # "0 1" "2" "3" against "0" "1 2 3"
    assert _spelled(d, gw) == _spelled(d, bw) == [[0, 1, 2, 3]]


def test_the_fewest_token_parse_never_loses_and_both_are_lossless(robosuite_tokenizer):
    tok, chunks = robosuite_tokenizer
    stream = tok._streams["panda"]
    sym, place = stream.symbols_and_places(tok.encode_codes(chunks, "panda"))
    train, test = slice(0, len(sym) // 2), slice(len(sym) // 2, None)
    d = PlaceDictionary.fit(sym[train], place[train], tok.alphabet_size, min_count=2)
    greedy, gw = d.encode(sym[test], place[test])
    best, bw = d.encode(sym[test], place[test], optimal=True)
    assert (best <= greedy).all()
    expected = [r[r >= 0].tolist() for r in sym[test]]
    assert _spelled(d, gw) == expected and _spelled(d, bw) == expected
    assert greedy.tolist() == [sum(1 if w >= 0 else 2 for w in row) for row in gw]


def test_quick_run_writes_its_tables(tmp_path):
    cmd = [sys.executable, "-m", "benchmarks.tokenizers.positional", "--quick", "--root", str(REPO / "tests" / "data"),
           "--out", str(tmp_path)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert {p.name for p in tmp_path.iterdir()} == {"tokenizer_positional_quick.json", "tokenizer_positional_quick.md"}
    result = json.loads((tmp_path / "tokenizer_positional_quick.json").read_text())
    for step, p in result["points"]["robosuite"].items():
        base = p["default family"]
        assert {v["mae_norm"] for v in p.values()} == {base["mae_norm"]}, step  # one set of codes: one error
        assert p["memoryless Tunstall, fewest-token parse"]["tokens"] <= p["memoryless Tunstall"]["tokens"], step
        assert all(0.5 * base["tokens"] < v["tokens"] < 1.5 * base["tokens"] for v in p.values()), step

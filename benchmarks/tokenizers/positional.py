"""Round 9 of issue 14: a coder whose words depend on where they start, the one lever round 8 left with room.

Round 8 measured that BPE spends 1.10-1.41x the tokens of an ideal memoryless coder that knows each symbol's stream
position. This study builds such a coder and measures it on held-out chunks: a **place dictionary**, a
variable-to-fixed code (Tunstall-like, fitted on the data) with one dictionary per start place.

- Every stream position ("place") has its own dictionary of up to ``vocab`` symbol strings, the strings that start
  there in the training streams at least ``min_count`` times (with the place known, a string's count can only fall
  as it grows, so the set is prefix-closed: a trie). Past ``vocab`` the most frequent (then shortest) are kept.
- Encoding walks the trie from the current place and takes the longest string it holds (greedy, as Tunstall's
  parse); the id is that string's rank at its start place, so one id means a different string at each place.
  The place after a word follows from the word (an end-of-DoF symbol jumps to the next DoF), so the parse is
  decodable, with the grammar knowing where it is.
- A symbol the training streams never had at a place costs an escape id and the symbol (two tokens).
- ``within DoF``: words never cross a DoF boundary, so a word's meaning depends only on its DoF and where in the
  DoF it starts: a smaller state for a policy to track.

The symbols are the default's own (same codes, same decode), so a coder's ratio to BPE is its token ratio at the
same error, and the matched table multiplies the default's ratio to FAST.

    python -m benchmarks.tokenizers.positional           # robosuite, PUMA (choose), Adroit, MyoDM hand (report)
    python -m benchmarks.tokenizers.positional --quick   # robosuite, two steps

Writes ``tokenizer_positional.{json,md}`` to ``--out``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RunInfo, write_results
from benchmarks.tokenizers.entropy_bound import MATCHED_MAE, cross_entropy_bits
from benchmarks.tokenizers.levers import (
    DEFAULT_STEP,
    QUICK_STEPS,
    STEPS,
    _fit,
    coder_windows,
    decode_codes,
    family_config,
    matched_rows,
    point,
)

#: (label, dictionary, parse) of the coders measured: ``counts:m`` the strings seen >= m times, ``model`` the
#: memoryless model's Tunstall dictionary (``model:dof``: words that stop at a DoF's end); ``greedy`` or ``optimal``.
CODERS = (("counted strings >= 2", "counts:2", "greedy"),
          ("memoryless Tunstall", "model", "greedy"),
          ("memoryless Tunstall, fewest-token parse", "model", "optimal"),
          ("memoryless Tunstall within DoF", "model:dof", "greedy"))  # fmt: skip
MAX_LEN = 24


@dataclass
class PlaceDictionary:
    """A trie of symbol strings per start place. Node ``n`` extends ``parent[n]`` (``-1``: a root) by
    ``symbol[n]``; ``word[n]`` is its id at its start place ``start[n]``; children are found by ``key = parent * A
    + symbol`` (a root's key: ``-(place + 1) * A - symbol``) in the sorted ``keys``."""

    parent: np.ndarray
    symbol: np.ndarray
    word: np.ndarray
    start: np.ndarray
    keys: np.ndarray
    child: np.ndarray
    alphabet: int
    vocab: int

    @property
    def words(self) -> int:
        return len(self.parent)

    @classmethod
    def fit(cls, sym: np.ndarray, place: np.ndarray, alphabet: int, *, vocab: int = 2048, min_count: int = 2,
            max_len: int = MAX_LEN) -> PlaceDictionary:  # fmt: skip
        """From training rows ``sym`` / ``place`` ``[B, S]`` (-1 after a row's end, as
        :meth:`~omnisat_train.tokenizer.stream.CodeStream.symbols_and_places` gives them): the strings of up to
        ``max_len`` symbols seen at least ``min_count`` times from their start place (every single symbol seen)."""
        rows, cols = np.nonzero(sym >= 0)
        lengths = (sym >= 0).sum(1)
        # Level 1: every (place, symbol) seen; deeper levels only from strings that stayed frequent.
        node_of = -(place[rows, cols].astype(np.int64) + 1)  # the root "parent" of each start
        parents, symbols, counts, depths, starts = [], [], [], [], []
        n_nodes = 0
        for depth in range(1, max_len + 1):
            at = cols + depth - 1
            ok = at < lengths[rows]
            rows, cols, node_of, at = rows[ok], cols[ok], node_of[ok], at[ok]
            s = sym[rows, at].astype(np.int64)
            key = node_of * alphabet + s if depth > 1 else (node_of * alphabet - s)  # roots: negative keys
            uniq, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
            keep = cnt >= (1 if depth == 1 else min_count)
            ids = np.full(len(uniq), -1)
            ids[keep] = n_nodes + np.arange(keep.sum())
            n_nodes += int(keep.sum())
            first = np.unique(inv, return_index=True)[1]
            parents.append(np.where(depth == 1, -1, node_of[first])[keep])
            symbols.append(s[first][keep])
            counts.append(cnt[keep])
            depths.append(np.full(int(keep.sum()), depth))
            starts.append(place[rows[first], cols[first]][keep].astype(np.int64))
            node_of = ids[inv]
            alive = node_of >= 0
            rows, cols, node_of = rows[alive], cols[alive], node_of[alive]
            if not len(rows):
                break
        parent, symbol, count, depth, start = (np.concatenate(a) for a in (parents, symbols, counts, depths, starts))
        return cls.from_nodes(parent, symbol, start, count.astype(np.float64), depth, alphabet, vocab)

    @classmethod
    def fit_model(cls, sym: np.ndarray, place: np.ndarray, alphabet: int, next_place: np.ndarray, *,
                  vocab: int = 2048) -> PlaceDictionary:  # fmt: skip
        """Tunstall's dictionary under a memoryless model: one categorical per place, fitted on the training rows
        (the symbols seen there). Per start place the ``vocab - 1`` most probable strings (a string's probability:
        the product of its symbols' at the places they fall on), found best-first. ``next_place`` ``[S,
        alphabet]``: the place after reading a symbol at a place (``S``: the stream's end)."""
        import heapq

        length = next_place.shape[0]
        ok = sym >= 0
        counts = np.zeros((length, alphabet))
        np.add.at(counts, (place[ok], sym[ok]), 1.0)
        with np.errstate(divide="ignore"):  # a symbol never seen at a place: log 0, never expanded
            logp = np.log(counts / np.maximum(counts.sum(1, keepdims=True), 1))
        # Per place, its symbols by descending probability: a node's children are generated one at a time (the
        # next sibling is pushed when a node is popped), so each pop costs two pushes, not one per symbol.
        ranked = [np.flatnonzero(counts[q])[np.argsort(-counts[q][counts[q] > 0], kind="stable")]
                  for q in range(length)]  # fmt: skip
        parent, symbol, start, score, depth = [], [], [], [], []
        for p0 in range(length):
            if not len(ranked[p0]):
                continue
            # heap items: (-log p, tiebreak, parent node, its log p, place, rank among that place's symbols, depth)
            heap = [(-logp[p0, ranked[p0][0]], 0, -1, 0.0, p0, 0, 1)]
            made, tick = 0, 1
            while heap and made < vocab - 1:
                neg, _, par, plogp, q, r, d = heapq.heappop(heap)
                s_ = int(ranked[q][r])
                node = len(parent)
                parent.append(par), symbol.append(s_), start.append(p0), score.append(-neg), depth.append(d)
                made += 1
                if r + 1 < len(ranked[q]):  # the next sibling
                    heapq.heappush(heap, (-(plogp + logp[q, ranked[q][r + 1]]), tick, par, plogp, q, r + 1, d))
                    tick += 1
                nq = int(next_place[q, s_])
                if nq < length and len(ranked[nq]):  # the first child
                    heapq.heappush(heap, (neg - logp[nq, ranked[nq][0]], tick, node, -neg, nq, 0, d + 1))
                    tick += 1
        arr = [np.asarray(x) for x in (parent, symbol, start, score, depth)]
        return cls.from_nodes(*arr, alphabet, vocab)

    @classmethod
    def from_nodes(cls, parent: np.ndarray, symbol: np.ndarray, start: np.ndarray, score: np.ndarray,
                   depth: np.ndarray, alphabet: int, vocab: int) -> PlaceDictionary:  # fmt: skip
        """Keep per start place the ``vocab - 1`` best-scoring nodes (the shorter first on a tie: a parent scores
        at least its child, so what is kept stays prefix-closed); a node's id is its rank; the last id escapes."""
        order = np.lexsort((depth, -score, start))
        rank = np.empty(len(order), dtype=np.int64)
        starts_sorted = start[order]
        first_of = np.searchsorted(starts_sorted, starts_sorted)
        rank[order] = np.arange(len(order)) - first_of
        kept = rank < vocab - 1
        remap = np.full(len(parent), -1)
        remap[kept] = np.arange(kept.sum())
        parent, symbol, rank, start = parent[kept], symbol[kept], rank[kept], start[kept]
        parent = np.where(parent >= 0, remap[np.maximum(parent, 0)], -1)
        key = np.where(parent >= 0, parent * alphabet + symbol, -(start + 1) * alphabet - symbol)
        o = np.argsort(key)
        return cls(parent, symbol, rank, start, key[o], np.arange(len(key))[o], alphabet, vocab)

    def _lookup(self, key: np.ndarray) -> np.ndarray:
        i = np.minimum(np.searchsorted(self.keys, key), len(self.keys) - 1)
        return np.where(self.keys[i] == key, self.child[i], -1)

    def _walk(self, sym: np.ndarray, place: np.ndarray, rows: np.ndarray, i: np.ndarray,
              limit: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """From ``(rows, i)``: the node of the longest word there (at most ``limit`` symbols; -1: the symbol is
        not in the place's dictionary) and its length (1 for an escaped symbol)."""
        lengths = (sym[rows] >= 0).sum(1) if limit is None else i + limit
        width = sym.shape[1]
        s = sym[rows, i].astype(np.int64)
        node = self._lookup(-(place[rows, i].astype(np.int64) + 1) * self.alphabet - s)
        depth = np.ones(len(rows), dtype=np.int64)
        walking = node >= 0
        while walking.any():
            j = np.minimum(i + depth, width - 1)
            nxt = np.where(walking & (i + depth < lengths), sym[rows, j], -1).astype(np.int64)
            child = np.where(nxt >= 0, self._lookup(np.maximum(node, 0) * self.alphabet + nxt), -1)
            walking &= child >= 0
            node = np.where(walking, child, node)
            depth += walking
        return node, depth

    def encode(self, sym: np.ndarray, place: np.ndarray, *, optimal: bool = False) -> tuple[np.ndarray, list[list[int]]]:
        """Tokens per row ``[B]`` and the words (node ids; ``-1 - symbol`` for an escaped symbol, two tokens):
        the greedy longest-match parse, or with ``optimal`` the fewest tokens (a shortest path over the words
        each position starts: every prefix of a word is a word)."""
        b, width = sym.shape
        lengths = (sym >= 0).sum(1)
        take = None
        if optimal:
            rows, cols = np.nonzero(sym >= 0)
            node, longest = self._walk(sym, place, rows, cols)
            most = np.zeros((b, width + 1), dtype=np.int64)
            most[rows, cols] = longest
            cost1 = np.ones((b, width + 1), dtype=np.int64)
            cost1[rows, cols] = np.where(node >= 0, 1, 2)
            cost = np.zeros((b, width + 1), dtype=np.int64)  # tokens from each position to the row's end
            take = np.zeros((b, width + 1), dtype=np.int64)
            for i in range(width - 1, -1, -1):
                live = i < lengths
                best = np.where(live, cost1[:, i] + cost[:, i + 1], 0)
                take[:, i] = 1
                for ln in range(2, int(most[:, i].max(initial=1)) + 1):
                    c = 1 + cost[:, min(i + ln, width)]
                    better = live & (ln <= most[:, i]) & (c < best)
                    best = np.where(better, c, best)
                    take[better, i] = ln
                cost[:, i] = best
        pos = np.zeros(b, dtype=np.int64)
        tokens = np.zeros(b, dtype=np.int64)
        words: list[list[int]] = [[] for _ in range(b)]
        live = np.flatnonzero(pos < lengths)
        while len(live):
            i = pos[live]
            node, depth = self._walk(sym, place, live, i, None if take is None else take[live, i])
            tokens[live] += np.where(node >= 0, 1, 2)
            for r, n, sy in zip(live.tolist(), node.tolist(), sym[live, i].tolist(), strict=True):
                words[r].append(n if n >= 0 else -1 - sy)
            pos[live] += depth
            live = live[pos[live] < lengths[live]]
        return tokens, words

    def spell(self, word: int) -> list[int]:
        """The symbols of one word (node id, or ``-1 - symbol`` for an escaped symbol)."""
        if word < 0:
            return [-1 - word]
        out = []
        while word >= 0:
            out.append(int(self.symbol[word]))
            word = int(self.parent[word])
        return out[::-1]


def coder_points(data: dict, step: float) -> dict[str, dict[str, float]]:
    """At ``step``: the default family's point (its own BPE), a BPE refit on the coders' windows, and each place
    dictionary of :data:`CODERS` over the same symbols (the same error)."""
    from omnisat_train.tokenizer.bpe import CodeBPE

    emb = data["name"]
    tok = _fit(data, family_config(step))
    stream = tok._streams[emb]
    test = tok.encode_codes(data["test_chunks"], emb, clip=True)
    base = point(data, tok, test, decode_codes(tok, emb, test, data["T"]))
    out = {"default family": base}
    train = tok.encode_codes(coder_windows(data), emb, clip=True)
    tr_sym, tr_place = stream.symbols_and_places(train)
    te_sym, te_place = stream.symbols_and_places(test)
    same_error = {"mae_norm": base["mae_norm"]}
    # What a coder that knows the place could reach: the entropy of the test codes under one categorical per stream
    # position (memoryless), and split by whether the previous code was its position's most common one (round 3's
    # context), in 11-bit tokens.
    for label, context in (("ideal: memoryless per place", False), ("ideal: per place, previous code", True)):
        out[label] = {"tokens": cross_entropy_bits(train, test, context=context) / np.log2(2048), **same_error}
    bpe = CodeBPE.train([tr_sym], tok.alphabet_size, 2048)
    out["BPE refit"] = {"tokens": float(np.mean([len(i) for i in bpe.encode(te_sym)])), **same_error}
    dof_start = np.zeros(stream.length, dtype=bool)
    dof_start[stream._run_starts] = True
    next_place = np.broadcast_to(np.arange(1, stream.length + 1)[:, None], (stream.length, tok.alphabet_size)).copy()
    if stream.eod is not None:
        next_place[:, stream.eod] = np.where(stream.run_end >= 0, stream.run_end, stream.length)
    fitted: dict[str, PlaceDictionary] = {}
    for label, kind, parse in CODERS:
        if kind not in fitted:
            if kind.startswith("model"):
                # Within a DoF: a word ends where the next DoF starts (as if the stream ended there).
                nxt = np.where(dof_start[np.minimum(next_place, stream.length - 1)] | (next_place >= stream.length),
                               stream.length, next_place) if kind.endswith("dof") else next_place  # fmt: skip
                fitted[kind] = PlaceDictionary.fit_model(tr_sym, tr_place, tok.alphabet_size, nxt)
            else:
                fitted[kind] = PlaceDictionary.fit(tr_sym, tr_place, tok.alphabet_size,
                                                   min_count=int(kind.split(":")[1]))  # fmt: skip
        coder = fitted[kind]
        tokens, words = coder.encode(te_sym, te_place, optimal=parse == "optimal")
        for row, w in zip(te_sym[:50], words[:50], strict=False):  # lossless (a spot check on every run)
            assert [s for x in w for s in coder.spell(x)] == row[row >= 0].tolist()
        escapes = sum(x < 0 for w in words for x in w)
        out[label] = {"tokens": float(tokens.mean()), "words": coder.words, "escapes per chunk":
                      escapes / len(words), **same_error}  # fmt: skip
    return out


def _table(result: dict[str, Any]) -> str:
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    out = ["Default family's tokens (its own BPE) over the coder's at matched test MAE (above 1: the coder wins):",
           "", "| dataset | coder | steps | " + " | ".join(f"{m:g}" for m in MATCHED_MAE) + " |",
           "|---|---|---|" + "---|" * len(MATCHED_MAE)]  # fmt: skip
    for r in result["matched"]:
        out.append(f"| {r['dataset']} | {r['lever']} | {r['steps']} | "
                   + " | ".join(f(r["ratio"][f"{m:g}"]) for m in MATCHED_MAE) + " |")  # fmt: skip
    out += ["", "Every point (tokens per test chunk; words: the dictionary's entries over all places):", "",
            "| dataset | step | coder | tokens | BPE refit / coder | words | escapes per chunk | MAE |",
            "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for ds, per_step in result["points"].items():
        for step, coders in per_step.items():
            ref = coders["BPE refit"]["tokens"]
            for k, v in coders.items():
                out.append(f"| {ds} | {step} | {k} | {v['tokens']:.2f} | {ref / v['tokens']:.3f} | "
                           f"{v.get('words', '-')} | {v.get('escapes per chunk', 0):.3f} | {v['mae_norm']:.4g} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from threadpoolctl import threadpool_limits

    from benchmarks.tokenizers.data import load_or_skip, study_parser

    p = study_parser("positional", __doc__, "robosuite,puma,adroit_door,myodm_hand", "robosuite only, two steps")
    a = p.parse_args(argv)
    info, t0 = RunInfo.start(), time.perf_counter()
    names = ["robosuite"] if a.quick else a.datasets.split(",")
    steps = QUICK_STEPS if a.quick else STEPS
    points: dict[str, dict[str, Any]] = {}
    matched: list[dict[str, Any]] = []
    with threadpool_limits(1, "blas"):
        for ds in names:
            data = load_or_skip(ds, a.root)
            if data is None:
                continue
            per_step = {}
            for step in steps:
                per_step[step] = coder_points(data, step)
                print(json.dumps({"dataset": ds, "step": step, **per_step[step]}), flush=True)
            points[ds] = {f"{s:g}": v for s, v in per_step.items()}
            matched += matched_rows(ds, per_step)
    name = "tokenizer_positional" + ("_quick" if a.quick else "")
    result = {**info.metadata(), "seconds": round(time.perf_counter() - t0, 1), "quick": a.quick,
              "coders": [list(c) for c in CODERS], "max_len": MAX_LEN, "default_step": DEFAULT_STEP,
              "points": points, "matched": matched}  # fmt: skip
    table = _table(result)
    write_results(Path(a.out), name, result, table)
    print(table)
    return result


if __name__ == "__main__":
    main()

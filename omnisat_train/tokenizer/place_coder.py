"""The place coder (``OmniSATConfig.coder = "place"``): a variable-to-fixed code whose words depend on their place.

BPE gives every id one meaning everywhere; much of what it then spends goes on not knowing where in the stream a
symbol sits (a low KLT component is wide, a high one narrow: docs/tokenizer.md, round 9). The place coder knows:

- every stream place ``p`` has its own dictionary of up to ``vocab - 1`` symbol strings starting there: every
  symbol the training streams had at ``p``, then the most probable longer strings under a first-order model
  fitted on those streams (a symbol by its place and the symbol before it: Tunstall's rule, found best-first);
- an id is a word's rank at its place (0: the most probable), so one id means a different string at each place;
- the last id is the escape: a symbol valid at ``p`` that training never had there is written as the escape and
  the symbol itself (two ids), so every stream is codable without spending ids on symbols that almost never come;
- encoding takes the longest word at the current place, then continues at the place after it (an end-of-DoF symbol
  jumps to the next DoF): the place is always known from the ids before, which is what the decode and the packet
  grammar follow (:meth:`PlaceDictionary.grammar`: places ``0 .. S-1``, "escaped at ``p``" ``S + p``, the end
  ``2 S``).

One dictionary per embodiment (its stream's places). Stored in ``place_coder.safetensors``: per embodiment each
word's parent word (-1: a single symbol), last symbol, start place and id.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field

import numpy as np

from .grammar import PacketGrammar

#: Pseudo-counts of a place's own categorical in each (place, previous symbol) categorical of the fit's model: a
#: context seen a few times keeps close to the place's distribution, one seen thousands of times speaks for itself.
CONTEXT_PRIOR = 1.0


@dataclass
class PlaceDictionary:
    """One embodiment's words. Word ``n`` is word ``parent[n]`` (-1: none) followed by ``symbol[n]``, starting at
    place ``start[n]``, with id ``word[n]`` there (``< vocab - 1``: the last id is the escape); ``places`` is the
    stream length."""

    parent: np.ndarray
    symbol: np.ndarray
    start: np.ndarray
    word: np.ndarray
    places: int
    vocab: int
    next_place: np.ndarray
    """``[places, alphabet]``: the place after a symbol read at a place (``places``: the stream's end; -1: the
    symbol is not valid there)."""
    _derived: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        n, a = len(self.parent), self.next_place.shape[1]
        if not (len(self.symbol) == len(self.start) == len(self.word) == n):
            raise ValueError("PlaceDictionary: parent / symbol / start / word lengths differ")
        has = self.parent >= 0
        if (self.parent[has] >= np.flatnonzero(has)).any():
            raise ValueError("PlaceDictionary: a word's parent must come before it")
        if n and (self.word.min() < 0 or self.word.max() >= self.vocab - 1 or self.symbol.min() < 0
                  or self.symbol.max() >= a or self.start.min() < 0 or self.start.max() >= self.places):  # fmt: skip
            raise ValueError("PlaceDictionary: ids, symbols or places out of range")
        # Per word: its length and its end place (next_place followed from its start), a level at a time.
        depth, end = np.zeros(n, dtype=np.int64), np.full(n, -2, dtype=np.int64)
        ready = ~has
        depth[ready], end[ready] = 1, self.next_place[self.start[ready], self.symbol[ready]]
        done = ready
        while not done.all():
            ready = ~done & done[np.maximum(self.parent, 0)]
            at = end[self.parent[ready]]
            depth[ready] = depth[self.parent[ready]] + 1
            end[ready] = np.where((at >= 0) & (at < self.places), self.next_place[np.clip(at, 0, self.places - 1),
                                                                                  self.symbol[ready]], -1)  # fmt: skip
            done = done | ready
        if (end < 0).any():
            raise ValueError("PlaceDictionary: a word holds a symbol not valid at its place")
        table = np.full((self.places + 1, self.vocab), -1, dtype=np.int64)
        table[self.start, self.word] = np.arange(n)
        if (np.bincount(self.start * self.vocab + self.word, minlength=1) > 1).any():
            raise ValueError("PlaceDictionary: two words with the same id at one place")
        symbols = np.zeros((n, int(depth.max(initial=1))), dtype=np.int64)
        node = np.arange(n)
        for k in range(symbols.shape[1]):  # fill from each word's last symbol back
            live = node >= 0
            col = depth - 1 - k
            ok = live & (col >= 0)
            symbols[np.flatnonzero(ok), col[ok]] = self.symbol[node[ok]]
            node = np.where(ok, self.parent[np.maximum(node, 0)], -1)
        self._derived.update(depth=depth, end=end, table=table, symbols=symbols)
        key = np.where(self.parent >= 0, self.parent * a + self.symbol, -(self.start + 1) * a - self.symbol)
        self._derived["index"] = _HashIndex(key)

    # -- fitting --------------------------------------------------------------------------------------------
    @classmethod
    def fit(cls, sym: np.ndarray, place: np.ndarray, next_place: np.ndarray, vocab: int) -> PlaceDictionary:
        """Tunstall's words from training rows ``sym`` / ``place`` ``[B, S]`` (-1 after a row's end, as
        :meth:`~omnisat_train.tokenizer.stream.CodeStream.symbols_and_places` gives them), under a first-order
        model: a word's first symbol by its place's categorical, each next one by the categorical of (its place,
        the symbol before it), shrunk towards the place's own (:data:`CONTEXT_PRIOR` pseudo-counts). A memoryless
        model misses what BPE's merges see: a gripper code repeated over a chunk (Meta-World: 7.7 tokens per chunk
        with a memoryless model against BPE's 6.3, docs/tokenizer.md round 9)."""
        places, alphabet = next_place.shape
        valid = next_place >= 0
        if alphabet >= vocab:
            raise ValueError(f"place coder: the alphabet ({alphabet} symbols) must be smaller than vocab={vocab} "
                             "(an escaped symbol is written as its own id)")  # fmt: skip
        ok = sym >= 0
        counts = np.zeros((places, alphabet))
        np.add.at(counts, (place[ok], sym[ok]), 1.0)
        if (counts[~valid] > 0).any():
            raise ValueError("place coder: a training symbol is not valid at its place")
        p1 = counts / np.maximum(counts.sum(1, keepdims=True), 1)
        with np.errstate(divide="ignore"):
            logp1 = np.log(p1)  # -inf: never seen there
        ranked1 = [np.flatnonzero(counts[q] > 0)[np.argsort(-counts[q][counts[q] > 0], kind="stable")]
                   for q in range(places)]  # fmt: skip
        # Pair counts: (place of a symbol, the symbol before it in its row, the symbol).
        pair = ok[:, 1:] & ok[:, :-1]
        key = (place[:, 1:][pair].astype(np.int64) * alphabet + sym[:, :-1][pair]) * alphabet + sym[:, 1:][pair]
        keys, n = np.unique(key, return_counts=True)
        ctx_of = keys // alphabet
        ctx, first_at = np.unique(ctx_of, return_index=True)
        bounds = dict(zip(ctx.tolist(), zip(first_at.tolist(), [*first_at[1:].tolist(), len(keys)], strict=True),
                          strict=True))  # fmt: skip
        cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

        def following(q: int, prev: int) -> tuple[np.ndarray, np.ndarray]:
            """The symbols seen at ``q`` by descending probability after ``prev``, and their log probabilities."""
            if (q, prev) not in cache:
                cands = ranked1[q]
                lo_hi = bounds.get(q * alphabet + prev)
                if lo_hi is None:
                    cache[(q, prev)] = (cands, logp1[q, cands])
                else:
                    c = np.zeros(alphabet)
                    c[keys[lo_hi[0] : lo_hi[1]] % alphabet] = n[lo_hi[0] : lo_hi[1]]
                    p = (c[cands] + CONTEXT_PRIOR * p1[q, cands]) / (c[cands].sum() + CONTEXT_PRIOR)
                    o = np.argsort(-p, kind="stable")
                    cache[(q, prev)] = (cands[o], np.log(p[o]))
            return cache[(q, prev)]

        parent, symbol, start, score, depths = [], [], [], [], []

        def add(par: int, s: int, p0: int, lp: float) -> int:
            parent.append(par), symbol.append(s), start.append(p0), score.append(lp)
            depths.append(1 if par < 0 else depths[par] + 1)
            return len(parent) - 1

        tick = itertools.count()  # heap tiebreak: first pushed, first popped

        def push_first_child(heap: list, node: int, lp: float, s: int, q: int) -> None:
            nq = int(next_place[q, s])
            if nq < places and len(ranked1[nq]):
                _, lps = following(nq, s)
                heapq.heappush(heap, (-(lp + lps[0]), next(tick), node, lp, nq, s, 0))

        for p0 in range(places):
            # heap items: (-log p, tiebreak, parent word, its log p, place, the symbol before, rank after it)
            heap: list[tuple[float, int, int, float, int, int, int]] = []
            singles = ranked1[p0]  # every symbol seen at p0 (most frequent first); the rest escape
            for s in singles[: vocab - 1].tolist():
                push_first_child(heap, add(-1, s, p0, float(logp1[p0, s])), float(logp1[p0, s]), s, p0)
            # Longer words, most probable first; a node's children come one at a time (the next sibling is pushed
            # when one is popped), so each word costs two heap pushes, not one per symbol.
            for _ in range(vocab - 1 - min(len(singles), vocab - 1)):
                if not heap:
                    break
                neg, _, par, plp, q, prev, r = heapq.heappop(heap)
                syms, lps = following(q, prev)
                s = int(syms[r])
                node = add(par, s, p0, -neg)
                if r + 1 < len(syms):
                    heapq.heappush(heap, (-(plp + lps[r + 1]), next(tick), par, plp, q, prev, r + 1))
                push_first_child(heap, node, -neg, s, q)
        parent_a, symbol_a, start_a = (np.asarray(x, dtype=np.int64) for x in (parent, symbol, start))
        score_a = np.asarray(score)
        # Ids by rank at each place: the most probable first (a word is never more probable than its prefix, and
        # the shorter goes first on a tie).
        depth = np.asarray(depths, dtype=np.int64)
        order = np.lexsort((symbol_a, depth, -score_a, start_a))
        first = np.searchsorted(start_a[order], start_a[order])
        word = np.empty(len(order), dtype=np.int64)
        word[order] = np.arange(len(order)) - first
        return cls(parent_a, symbol_a, start_a, word, places, vocab, next_place)

    # -- encode / decode ------------------------------------------------------------------------------------
    def _lookup(self, key: np.ndarray) -> np.ndarray:
        return self._derived["index"].get(key)

    @property
    def escape(self) -> int:
        """The id that writes the next symbol as its own id (a symbol training never had at this place)."""
        return self.vocab - 1

    def encode(self, sym: np.ndarray, place: np.ndarray) -> list[list[int]]:
        """Ids per row of ``sym`` / ``place`` ``[B, S]``: the longest word at each place, left to right.

        The longest word from *every* position is found first, all at once (a trie walk whose batch shrinks as
        words end), then each row hops from word to word: a few large array operations instead of a walk per token
        (3-4x faster on the throughput batch)."""
        alphabet = self.next_place.shape[1]
        b, width = sym.shape
        lengths = (sym >= 0).sum(1)
        rows, cols = np.nonzero(sym >= 0)
        at = place[rows, cols].astype(np.int64)
        if len(rows) and (self.next_place[at, sym[rows, cols]] < 0).any():
            k = np.flatnonzero(self.next_place[at, sym[rows, cols]] < 0)[0]
            raise ValueError(f"place coder: symbol {sym[rows[k], cols[k]]} is not valid at place {at[k]}")
        node = self._lookup(-(at + 1) * alphabet - sym[rows, cols])
        depth = np.ones(len(rows), dtype=np.int64)
        act = np.flatnonzero((node >= 0) & (cols + 1 < lengths[rows]))
        while len(act):
            child = self._lookup(node[act] * alphabet + sym[rows[act], cols[act] + depth[act]])
            hit = child >= 0
            act = act[hit]
            node[act] = child[hit]
            depth[act] += 1
            act = act[cols[act] + depth[act] < lengths[rows[act]]]
        word = np.full((b, width), -1, dtype=np.int64)  # -1: escape the symbol
        hop = np.zeros((b, width), dtype=np.int64)
        word[rows, cols] = np.where(node >= 0, self.word[np.maximum(node, 0)], -1)
        hop[rows, cols] = depth
        # Each row from its first symbol, one word (or an escape and its symbol) at a time.
        pos = np.zeros(b, dtype=np.int64)
        out_rows, out_ids = [], []
        live = np.flatnonzero(lengths > 0)
        while len(live):
            here = pos[live]
            w = word[live, here]
            esc = w < 0
            out_rows += [live, live[esc]]
            out_ids += [np.where(esc, self.escape, w), sym[live[esc], here[esc]].astype(np.int64)]
            pos[live] = here + hop[live, here]
            live = live[pos[live] < lengths[live]]
        if not out_rows:
            return [[] for _ in range(b)]
        r, ids = np.concatenate(out_rows), np.concatenate(out_ids)
        # Each row's ids in the order they were made: per hop, the word (or escape) before the escaped symbol.
        seq = np.concatenate([np.full(len(x), i) for i, x in enumerate(out_rows)])
        order = np.lexsort((seq, r))
        return [x.tolist() for x in np.split(ids[order], np.cumsum(np.bincount(r, minlength=b))[:-1])]

    def decode_arrays(self, flat: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ids of every row back to back (``lengths[i]`` for row ``i``) -> ``(symbols back to back, symbols per row,
        ids dropped per row)``, what :meth:`~omnisat_train.tokenizer.stream.CodeStream.to_codes` reads. An id that
        is no word at its place (or no valid symbol after an escape, or comes after a full packet) ends the row: it
        and the ids after it are dropped, and so is an escape with nothing after it."""
        b = len(lengths)
        table, end = self._derived["table"], self._derived["end"]
        n_words, alphabet = len(self.parent), self.next_place.shape[1]
        starts = np.cumsum(lengths) - lengths
        at = np.zeros(b, dtype=np.int64)  # current place per row
        escaped = np.zeros(b, dtype=bool)
        consumed = np.zeros(b, dtype=np.int64)
        ok = np.ones(b, dtype=bool)
        # Per (row, id): the entry it spells: a word, or n_words + s for an escaped symbol s; -1 none.
        picks = np.full((b, int(lengths.max(initial=0))), -1, dtype=np.int64)
        for k in range(picks.shape[1]):
            live = np.flatnonzero(ok & (k < lengths))
            if not len(live):
                break
            v = flat[starts[live] + k].astype(np.int64)
            here = at[live]
            inside = here < self.places
            esc = escaped[live]
            # An escaped symbol: valid at the place.
            raw = esc & inside & (v >= 0) & (v < alphabet)
            raw_next = np.where(raw, self.next_place[np.minimum(here, self.places - 1), np.clip(v, 0, alphabet - 1)], -1)
            # A word, or the escape.
            node = np.where(~esc & inside & (v >= 0) & (v < self.vocab),
                            table[np.minimum(here, self.places), np.clip(v, 0, self.vocab - 1)], -1)  # fmt: skip
            opens = ~esc & inside & (v == self.escape)
            good_raw, good_word = raw_next >= 0, node >= 0
            bad = ~(good_raw | good_word | opens)
            ok[live[bad]] = False
            picks[live[good_raw], k] = n_words + v[good_raw]
            picks[live[good_word], k] = node[good_word]
            at[live[good_raw]] = raw_next[good_raw]
            at[live[good_word]] = end[node[good_word]]
            consumed[live] += np.where(good_raw, 2, good_word.astype(np.int64))  # an escape counts with its symbol
            escaped[live] = opens
        dropped = lengths - consumed
        picked = picks[picks >= 0]  # row-major: each row's entries in order
        width = np.where(picked < n_words, self._derived["depth"][np.minimum(picked, max(n_words - 1, 0))], 1)
        spelled = np.zeros((len(picked), max(self._derived["symbols"].shape[1], 1)), dtype=np.int64)
        is_word = picked < n_words
        spelled[is_word, : self._derived["symbols"].shape[1]] = self._derived["symbols"][picked[is_word]]
        spelled[~is_word, 0] = picked[~is_word] - n_words
        flat_sym = spelled[np.arange(spelled.shape[1])[None] < width[:, None]]
        per_row = np.bincount(np.repeat(np.arange(b), (picks >= 0).sum(1)), weights=width, minlength=b).astype(np.int64)
        return flat_sym, per_row, dropped

    def grammar(self) -> PacketGrammar:
        """Which id may come next: states ``0 .. S-1`` the places, ``S + p`` after an escape at ``p``, ``2 S`` the
        packet's end (so a packet has at most ``2 S`` ids: :attr:`PacketGrammar.length`)."""
        s, v = self.places, self.vocab
        table, end = self._derived["table"], self._derived["end"]
        nxt = np.full((2 * s + 1, v), -1, dtype=np.int64)
        nxt[:s] = np.where(table[:s] >= 0, end[np.maximum(table[:s], 0)], -1)
        nxt[s : 2 * s, : self.next_place.shape[1]] = self.next_place
        nxt[nxt == s] = 2 * s  # the stream's end is the packet's end
        nxt[:s, self.escape] = s + np.arange(s)
        lengths = np.ones(v, dtype=np.int64)
        np.maximum.at(lengths, self.word, self._derived["depth"])
        return PacketGrammar(length=2 * s, token_lengths=lengths, next_position=nxt)

    @classmethod
    def from_tensors(cls, t: dict[str, np.ndarray], prefix: str, next_place: np.ndarray, vocab: int) -> PlaceDictionary:
        """The inverse of :meth:`tensors` (checked: a malformed table raises ``ValueError``)."""
        get = lambda k: np.asarray(t[f"{prefix}.{k}"], dtype=np.int64)  # noqa: E731
        return cls(get("parent"), get("symbol"), get("start"), get("word"), next_place.shape[0], vocab, next_place)

    def tensors(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}.parent": self.parent.astype(np.int64), f"{prefix}.symbol": self.symbol.astype(np.int64),
                f"{prefix}.start": self.start.astype(np.int64), f"{prefix}.word": self.word.astype(np.int64)}  # fmt: skip

    @property
    def words(self) -> int:
        return len(self.parent)

    def spell(self, word: int) -> list[int]:
        """The symbols of word ``word`` (an index into the tables, not an id)."""
        return self._derived["symbols"][word, : self._derived["depth"][word]].tolist()


class _HashIndex:
    """``key -> position`` of distinct int64 keys, -1 where absent: open addressing with linear probing at load
    <= 1/4, every query of a batch probed at once. (A binary search over the sorted keys, 19 cache misses per query
    for 0.37M words, was 60% of the encode.)"""

    def __init__(self, keys: np.ndarray) -> None:
        size = 1 << max(4, int(np.ceil(np.log2(max(len(keys), 1) * 4))))
        self.mask = size - 1
        self.keys = np.full(size, np.iinfo(np.int64).min, dtype=np.int64)  # never a key: empty
        self.values = np.full(size, -1, dtype=np.int64)
        slot = self._hash(keys)
        todo = np.arange(len(keys))
        while len(todo):  # place each key at its first free slot; colliding keys retry one slot on
            s = slot[todo]
            free = self.values[s] < 0
            first = np.zeros(len(todo), dtype=bool)
            first[np.unique(s, return_index=True)[1]] = True  # one key per slot per round
            put = free & first
            self.keys[s[put]], self.values[s[put]] = keys[todo[put]], todo[put]
            slot[todo[~put]] = (s[~put] + 1) & self.mask
            todo = todo[~put]

    def _hash(self, keys: np.ndarray) -> np.ndarray:
        return ((keys.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)).astype(np.int64) & self.mask

    def get(self, keys: np.ndarray) -> np.ndarray:
        keys = np.asarray(keys, dtype=np.int64)
        out = np.full(len(keys), -1, dtype=np.int64)
        slot = self._hash(keys)
        todo = np.arange(len(keys))
        while len(todo):
            s = slot[todo]
            k = self.keys[s]
            hit = k == keys[todo]
            out[todo[hit]] = self.values[s[hit]]
            go_on = ~hit & (self.values[s] >= 0)  # an occupied slot of another key: probe the next
            slot[todo[go_on]] = (s[go_on] + 1) & self.mask
            todo = todo[go_on]
        return out

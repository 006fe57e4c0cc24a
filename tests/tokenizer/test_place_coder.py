"""The place coder (``OmniSATConfig.coder = "place"``): Tunstall's words per place on known rows, the ids by rank, the
longest-word parse, the decode's repairs, and the tokenizer with it on real robosuite data: the same codes and decode
as the BPE, fewer tokens, a grammar whose every path decodes strictly, saved and loaded with its hash."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from omnisat_train.tokenizer.artifacts import TokenizerFileError
from omnisat_train.tokenizer.config import OmniSATConfig, preset
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer
from omnisat_train.tokenizer.place_coder import PlaceDictionary

# Two places, three symbols; symbol 2 is not valid at place 1. After place 1 the stream ends (place 2).
NEXT = np.array([[1, 1, 1], [2, 2, -1]])


def _rows(*rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
    sym = np.full((len(rows), 2), -1)
    for i, r in enumerate(rows):
        sym[i, : len(r)] = r
    return sym, np.where(sym >= 0, np.arange(2)[None], -1)


@pytest.fixture(scope="module")
def small() -> PlaceDictionary:
    # Place 0: p(0) = .75, p(1) = .25, symbol 2 never seen; place 1: p(0) = p(1) = .5.
    return PlaceDictionary.fit(*_rows([0, 0], [0, 1], [0, 0], [1, 1]), NEXT, vocab=4)


def _words(d: PlaceDictionary, place: int) -> dict[int, list[int]]:
    return {int(d.word[n]): d.spell(n) for n in range(d.words) if d.start[n] == place}


def test_the_seen_symbols_and_the_most_probable_strings_are_words(small):
    # Place 0: its two seen symbols, then one longer word (three words, the fourth id escapes): "0 0" (p .375; "0 1"
    # ties and comes second). Ids by probability: "0" .75, "0 0" .375, "1" .25. Symbol 2, never seen, escapes.
    assert _words(small, 0) == {0: [0], 1: [0, 0], 2: [1]}
    # Place 1: its two symbols only (nothing follows it), in symbol order on the tie.
    assert _words(small, 1) == {0: [0], 1: [1]}
    assert small.escape == 3


def test_the_longest_word_is_taken_an_unseen_symbol_escapes_and_ids_decode_back(small):
    sym, place = _rows([0, 0], [0, 1], [2, 0], [1])
    ids = small.encode(sym, place)
    assert ids == [[1], [0, 1], [3, 2, 0], [2]]  # row 2: the escape, symbol 2 as its own id, then "0" at place 1
    flat, lengths = np.concatenate([np.array(i) for i in ids]), np.array([len(i) for i in ids])
    out, per_row, dropped = small.decode_arrays(flat, lengths)
    assert out.tolist() == [0, 0, 0, 1, 2, 0, 1] and per_row.tolist() == [2, 2, 2, 1] and dropped.tolist() == [0] * 4


def test_an_id_that_is_no_word_at_its_place_ends_the_row(small):
    # Row 0: id 2 at place 1 (two words there): it and the id after it are dropped. Row 1: an id after the packet
    # is full. Row 2: an id outside the vocabulary. Row 3: an escape with nothing after it. Row 4: an escaped 2,
    # then id 2 at place 1 again.
    flat = np.array([0, 2, 0, 1, 0, 9, 3, 3, 2, 2])
    out, per_row, dropped = small.decode_arrays(flat, np.array([3, 2, 1, 1, 3]))
    assert per_row.tolist() == [1, 2, 0, 0, 1] and dropped.tolist() == [2, 1, 1, 1, 1] and out.tolist() == [0, 0, 0, 2]


def test_the_grammar_follows_the_places_and_the_escapes(small):
    g = small.grammar()
    assert g.length == 4  # places 0, 1; escaped at 0, at 1; the end
    assert g.next_position.tolist() == [
        [1, 4, 1, 2],  # place 0: "0", "0 0" (to the end), "1", the escape
        [4, 4, -1, 3],  # place 1: "0", "1", no third word, the escape
        [1, 1, 1, -1],  # after an escape at place 0: any symbol valid there
        [4, 4, -1, -1],  # after an escape at place 1: symbols 0 and 1
        [-1, -1, -1, -1],
    ]
    assert g.check([3, 2, 0]) and g.check([1]) and not g.check([3]) and not g.check([0])


def test_malformed_tables_are_refused():
    with pytest.raises(ValueError, match="same id"):
        PlaceDictionary(np.array([-1, -1]), np.array([0, 1]), np.array([0, 0]), np.array([0, 0]), 2, 4, NEXT)
    with pytest.raises(ValueError, match="not valid"):
        PlaceDictionary(np.array([-1]), np.array([2]), np.array([1]), np.array([0]), 2, 4, NEXT)
    with pytest.raises(ValueError, match="parent"):
        PlaceDictionary(np.array([1, -1]), np.array([0, 0]), np.array([0, 0]), np.array([1, 0]), 2, 4, NEXT)
    with pytest.raises(ValueError, match="out of range"):  # the escape's id is no word's
        PlaceDictionary(np.array([-1]), np.array([0]), np.array([0]), np.array([3]), 2, 4, NEXT)
    with pytest.raises(ValueError, match="smaller than vocab"):
        PlaceDictionary.fit(*_rows([0, 0]), NEXT, vocab=3)


# -- the tokenizer with the place coder, on robosuite teleop -----------------------------------------------------
@pytest.fixture(scope="module")
def pair(panda_episodes) -> tuple[OmniSATTokenizer, OmniSATTokenizer]:
    """The default configuration fitted twice on episodes 0, 2, 4 of the five: BPE and place coder. (With one
    episode held out the place coder's dictionaries are learned from ~2k steps; on one of the five such splits it
    spends 4.6% more than the BPE: docs/tokenizer.md, round 9.)"""
    train = panda_episodes[0::2]
    fit = lambda coder: OmniSATTokenizer.fit(  # noqa: E731
        train, ActionLayout.single_arm(7), preset("default", coder=coder), embodiment="panda", progress=False)
    return fit("bpe"), fit("place")


@pytest.fixture(scope="module")
def held_out(panda_episodes) -> np.ndarray:
    """Windows of the other two episodes."""
    return np.stack([e[i : i + 30] for e in panda_episodes[1::2] for i in range(0, len(e) - 30, 5)])


def test_same_codes_and_decode_as_the_bpe_in_fewer_tokens(pair, held_out):
    bpe, place = pair
    np.testing.assert_array_equal(place.encode_codes(held_out, clip=True), bpe.encode_codes(held_out, clip=True))
    ids_b, ids_p = bpe.encode(held_out, clip=True), place.encode(held_out, clip=True)
    np.testing.assert_array_equal(place.decode(ids_p, 30), bpe.decode(ids_b, 30))
    n_b, n_p = np.mean([len(i) for i in ids_b]), np.mean([len(i) for i in ids_p])
    assert n_p < 0.98 * n_b, (n_p, n_b)  # 19.5 against 20.2
    assert place.vocab_size == 2048 and max(max(i) for i in ids_p) < 2048
    assert place.bpe is None and set(place.place) == {"panda"}


def test_every_path_through_the_grammar_decodes_strictly(pair, held_out):
    _, place = pair
    g = place.packet_grammar("panda")
    ids = place.encode(held_out, clip=True)
    assert all(g.check(i) for i in ids)
    rng = np.random.default_rng(0)
    walks = []
    for _ in range(20):  # what a constrained decoder can produce: any allowed id at each place
        p, walk = 0, []
        while p != g.length:
            v = int(rng.choice(np.flatnonzero(g.allowed[p])))
            walk.append(v)
            p = int(g.next_position[p, v])
        walks.append(walk)
    assert place.decode(walks, 30).shape == (20, 30, 7)  # strict: raises on any malformed packet


def test_save_load_keeps_ids_and_hash_and_names_a_bad_file(pair, held_out, tmp_path):
    _, place = pair
    place.save_pretrained(tmp_path / "tok")
    assert (tmp_path / "tok" / "place_coder.safetensors").is_file() and not (tmp_path / "tok" / "bpe.json").exists()
    back = OmniSATTokenizer.from_pretrained(tmp_path / "tok")
    assert back.encode(held_out, clip=True) == place.encode(held_out, clip=True) and back.content_hash == place.content_hash
    bad = tmp_path / "bad"
    shutil.copytree(tmp_path / "tok", bad)
    raw = bytearray((bad / "place_coder.safetensors").read_bytes())
    raw[-8:] = b"\xff" * 8  # the last word's start place: far out of range
    (bad / "place_coder.safetensors").write_bytes(bytes(raw))
    with pytest.raises(TokenizerFileError, match="malformed place coder"):
        OmniSATTokenizer.from_pretrained(bad)
    (bad / "place_coder.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"missing \['place_coder.safetensors'\]"):
        OmniSATTokenizer.from_pretrained(bad)


def test_the_bpe_default_keeps_its_config_dict():
    # A field added later is left out of the dict (and the content hash) while it holds the earlier behaviour.
    assert "coder" not in OmniSATConfig().to_dict()
    assert OmniSATConfig.from_dict(OmniSATConfig().to_dict()).coder == "bpe"
    assert dataclasses.replace(OmniSATConfig(), coder="place").to_dict()["coder"] == "place"
    with pytest.raises(ValueError, match="coder"):
        OmniSATConfig(coder="huffman")

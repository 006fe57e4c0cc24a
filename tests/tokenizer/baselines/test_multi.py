"""PerEmbodimentTokenizer: one-embodiment baselines behind one multi-embodiment id space."""

from __future__ import annotations

import numpy as np
import pytest

from omnisat_train.tokenizer.artifacts import TokenizerFileError
from omnisat_train.tokenizer.base import TokenizerInputError
from omnisat_train.tokenizer.baselines import (
    BEASTTokenizer,
    BinningTokenizer,
    FASTTokenizer,
    PerEmbodimentTokenizer,
)
from omnisat_train.tokenizer.layout import ActionLayout

ROBOT = ActionLayout(dim=7, position=(0, 1, 2), rotation=(3, 4, 5), gripper=(6,))
HAND = ActionLayout(dim=4, extra={"fingers": (0, 1, 2, 3)})


def _walks(n: int, t: int, d: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.normal(0, 0.05, (t, d)), axis=0).astype(np.float32) for _ in range(n)]


def _fit(cls, shared: bool) -> PerEmbodimentTokenizer:
    members = {
        "robot": cls.fit(_walks(12, 40, 7, 0), ROBOT, embodiment="robot", chunk_len=10, stride=2),
        "hand": cls.fit(_walks(12, 40, 4, 1), HAND, embodiment="hand", chunk_len=10, stride=2),
    }
    return PerEmbodimentTokenizer(members, shared_ids=shared)


def test_fast_members_get_disjoint_ranges_and_round_trip(tmp_path):
    tok = _fit(FASTTokenizer, shared=False)
    r, h = tok.members["robot"], tok.members["hand"]
    assert tok.offsets == {"robot": 0, "hand": r.vocab_size} and tok.vocab_size == r.vocab_size + h.vocab_size
    chunks = np.stack(_walks(3, 10, 4, 2))
    ids = tok.encode(chunks, embodiment="hand")
    assert all(r.vocab_size <= i < tok.vocab_size for seq in ids for i in seq)
    assert ids == [[i + r.vocab_size for i in seq] for seq in h.encode(chunks, clip=True)]
    np.testing.assert_allclose(tok.decode(ids, 10, "hand"), h.decode(h.encode(chunks, clip=True), 10))
    # A robot id in a hand packet is out of the hand's range: repaired and flagged, never silently decoded.
    bad = tok.decode([[0, *ids[0]]], 10, "hand", strict=False)
    assert not bad.valid[0] and bad.repairs[0]

    tok.save_pretrained(tmp_path / "tok")
    back = PerEmbodimentTokenizer.from_pretrained(tmp_path / "tok")
    assert back.content_hash == tok.content_hash and back.encode(chunks, embodiment="hand") == ids
    # The training side reads it by its kind, like every other saved action tokenizer.
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    loaded = load_action_tokenizer(tmp_path / "tok")
    assert isinstance(loaded, PerEmbodimentTokenizer) and loaded.content_hash == tok.content_hash


def test_binning_members_share_ids_and_clipping_is_counted():
    tok = _fit(BinningTokenizer, shared=True)
    assert tok.vocab_size == 256 and tok.offsets == {"robot": 0, "hand": 0}
    far = np.full((1, 10, 7), 50.0, dtype=np.float32)  # far beyond the fitted range
    assert tok.encode(far, embodiment="robot") and tok.clipped_chunks["robot"] == 1
    with pytest.raises(TokenizerInputError, match="outside the fitted range"):
        tok.encode(far, embodiment="robot", clip=False)
    with pytest.raises(TokenizerInputError, match="embodiment is required"):
        tok.encode(far)
    with pytest.raises(TokenizerInputError, match="unknown embodiment 'arm'"):
        tok.decode([[1, 2]], 10, "arm")
    assert tok.content_hash != _fit(BinningTokenizer, shared=False).content_hash


@pytest.mark.parametrize(
    "cls, shared", [(FASTTokenizer, False), (BinningTokenizer, True), (BEASTTokenizer, True)]
)
def test_packet_grammar_accepts_real_packets_and_only_strict_decodable_ones(cls, shared):
    """Every real encoding fits the grammar; every packet a constrained decoder can produce decodes strictly; for
    FAST the other member's ids are never allowed."""
    tok = _fit(cls, shared)
    chunks = np.stack(_walks(6, 10, 4, 3))
    g = tok.packet_grammar("hand", 10)
    assert all(g.check(ids) for ids in tok.encode(chunks, embodiment="hand"))
    if not shared:
        assert not g.allowed[:, : tok.offsets["hand"]].any()
    rng = np.random.default_rng(0)
    for _ in range(50):
        p, seq = 0, []
        while p < g.length:
            v = int(rng.choice(np.flatnonzero(g.allowed[p])))
            seq.append(v)
            p = int(g.next_position[p, v])
        assert g.check(seq)
        tok.decode([seq], 10, "hand", strict=True)  # raises on a malformed packet
    with pytest.raises(ValueError, match="needs the horizon"):
        tok.members["hand"].packet_grammar("hand")


@pytest.mark.parametrize(
    ("where", "damage", "what"),
    [
        ("tokenizer_config.json", lambda b: b[: len(b) // 2], "invalid JSON"),
        (
            "tokenizer_config.json",
            lambda b: b.replace(b'"shared_ids"', b'"shared"'),
            r"lacks the keys \['shared_ids'\]",
        ),
        ("tokenizer_config.json", lambda b: b.replace(b'"binning"', b'"bins"'), "unknown member kind 'bins'"),
        ("hand/tokenizer_config.json", lambda b: b"\xff" + b, "not valid UTF-8"),
        ("robot/state.safetensors", lambda b: b[:10], "not a readable safetensors file"),
    ],
)
def test_damaged_member_or_config_is_named(tmp_path, where, damage, what):
    _fit(BinningTokenizer, shared=True).save_pretrained(tmp_path / "tok")
    f = tmp_path / "tok" / where
    f.write_bytes(damage(f.read_bytes()))
    with pytest.raises(TokenizerFileError, match=f"^{f}: .*{what}"):
        PerEmbodimentTokenizer.from_pretrained(tmp_path / "tok")


def test_decode_takes_integer_ids_only():
    """The ids are shifted into the member's range after the integer check, never through int() (3.7 -> 3)."""
    tok = _fit(FASTTokenizer, shared=False)
    ids = tok.encode(np.stack(_walks(2, 10, 4, 2)), embodiment="hand")
    for bad in ([[float(i) for i in ids[0]]], [[str(i) for i in ids[0]]], [[True]]):
        with pytest.raises(TokenizerInputError, match=r"ids\[0\] must be a 1-D sequence of integers"):
            tok.decode(bad, 10, "hand", strict=False)
    with pytest.raises(TokenizerInputError, match="horizon must be a positive integer"):
        tok.decode(ids, 10.0, "hand")
    np.testing.assert_array_equal(
        tok.decode(np.asarray(ids[:1]), 10, "hand"), tok.decode(ids[:1], 10, "hand")
    )

"""Corrupt shards never train silently: checksums, id ranges and every load error name the file, key and member.

All on copies of the real smoke shards (Bridge frames at 16x16 grids of a 64-code VQ model, MediaPipe hands).
"""

import json
import re
import shutil
from itertools import islice
from pathlib import Path

import numpy as np
import pytest

from omnisat_train.core.packing import PackingCollator
from omnisat_train.core.vision import ImageLayout
from omnisat_train.data.loader import MixtureLoader, Packing
from omnisat_train.data.mixing import (
    Mixture,
    MixtureSource,
    MixtureStream,
    SourceIndex,
    load_mixture,
    vq_codebook_size,
)
from omnisat_train.data.pretokenize import pretokenize_embodiment
from omnisat_train.data.shard_format import SHARD_FORMAT, ShardFormatError, decode_episode
from omnisat_train.data.shards import ShardReader, ShardSet
from omnisat_train.smoke.build import smoke_sample_builder
from omnisat_train.training.data import estimate_steps_per_epoch, prepare_data, split_holdout

MIX = load_mixture("cpu_smoke")


@pytest.fixture
def shards(smoke, tmp_path) -> Path:
    """A private copy of both smoke shard sets (the data_root of ``cpu_smoke``)."""
    shutil.copytree(smoke.shards, tmp_path / "shards")
    return tmp_path / "shards"


def npy_data(reader: ShardReader, i: int, ext: str) -> tuple[int, int]:
    """(file offset, byte length) of the array data of member ``ext`` of sample ``i`` (after the npy header)."""
    offset, size = reader.index[i][1][ext]
    with open(reader.path, "rb") as f:
        f.seek(offset)
        head = f.read(10)
    start = 10 + int.from_bytes(head[8:10], "little")
    return offset + start, size - start


def flip_in_range(tar: Path, flips: dict[int, int], codebook: int, seed: int = 0) -> int:
    """Change ``flips[i]`` VQ codes of sample ``i`` to other valid codes, in place; returns the number changed."""
    reader = ShardReader(tar, verify=False)
    data = bytearray(tar.read_bytes())
    rng = np.random.default_rng(seed)
    changed = 0
    for i, n in flips.items():
        offset, size = npy_data(reader, i, "vq.npy")
        codes = np.frombuffer(data, dtype="<i2", count=size // 2, offset=offset).copy()
        at = rng.choice(codes.size, size=n, replace=False)
        codes[at] = (codes[at] + rng.integers(1, codebook, size=n)) % codebook  # another code, still in range
        data[offset : offset + size] = codes.tobytes()
        changed += n
    tar.write_bytes(bytes(data))
    return changed


def packed_loader(root: Path, smoke, workers: int) -> MixtureLoader:
    text, builder = smoke_sample_builder(smoke, max_length=2048)
    collate = PackingCollator(2048, text.pad_token_id, attn_implementation="flash_attention_2")
    packing = Packing(build=builder.build, collate=collate, seq_len=2048, episodes_per_round=24)
    return MixtureLoader(MIX, root, num_workers=workers, packing=packing)


# --------------------------------------------------------------------------------------------- checksums


def test_in_range_id_flips_are_caught(smoke, shards):
    """158 VQ codes of 4 samples changed to other valid codes: decodes fine unverified, refused verified."""
    tar = shards / "robot" / "shard-000000.tar"
    clean = ShardReader(tar, verify=False)[0]
    assert flip_in_range(tar, {0: 40, 1: 40, 2: 39, 3: 39}, codebook=64) == 158
    flipped = ShardReader(tar, verify=False)[0]  # what a reader without checksums trained on
    diff = sum(
        int((a != b).sum())
        for fa, fb in zip(clean.frames, flipped.frames)
        for a, b in zip(fa.views, fb.views)
    )
    assert diff == 40 and max(int(v.max()) for f in flipped.frames for v in f.views) < 64

    named = rf"{re.escape(str(tar))} sample 0 \('e000000000'\): member 'vq\.npy' does not match its crc32 checksum"
    with pytest.raises(ShardFormatError, match=named):
        list(ShardSet.open(shards / "robot"))
    with pytest.raises(ShardFormatError, match=named):
        read = ShardReader(tar)  # a bare reader verifies too whenever the journal is beside the tar
        read[0]
    # The training path: mixture stream and packed loader (worker processes too) fail on the first bad draw.
    bad_sample = r"shard-000000\.tar sample [0-3] \('e00000000[0-3]'\): member 'vq\.npy' does not match"
    with pytest.raises(ShardFormatError, match=bad_sample):
        list(islice(MixtureStream(MIX, shards), 200))
    with pytest.raises(ShardFormatError, match=bad_sample):
        list(islice(packed_loader(shards, smoke, workers=2), 6))


def test_every_member_is_checksummed_in_the_journal(smoke):
    journal = json.loads((smoke.shards / "robot" / "shard-000000.json").read_text())
    meta = ShardSet.open(smoke.shards / "robot").meta
    assert meta["format"] == SHARD_FORMAT and meta["checksum"] == "crc32"
    reader = ShardReader(smoke.shards / "robot" / "shard-000000.tar")
    assert [e["key"] for e in journal["episodes"]] == reader.keys
    for entry, (_, members) in zip(journal["episodes"], reader.index):
        assert (
            set(entry["checksums"]) == set(members) >= {"json", "vq.npy", "action_ids.npy", "instruction.npy"}
        )
        assert all(re.fullmatch(r"[0-9a-f]{8}", h) for h in entry["checksums"].values())


# --------------------------------------------------------------------------------------------- id ranges


@pytest.mark.parametrize(
    "field, member",
    [
        ("vq_codebook_size", "vq.npy"),
        ("action_vocab_size", "action_ids.npy"),
        ("text_vocab_size", "instruction.npy"),
    ],
)
def test_out_of_range_ids_name_shard_and_key(shards, field, member):
    """Ids beyond the vocab recorded with the shards (here: a lowered record) fail on read, naming where."""
    meta_path = shards / "robot" / "meta.json"
    meta = json.loads(meta_path.read_text())
    assert isinstance(meta[field], int) and meta[field] > 1
    meta[field] = 1
    meta_path.write_text(json.dumps(meta))
    pattern = (
        rf"shard-000000\.tar sample 0 \('e000000000'\): member '{re.escape(member)}': id \d+ outside \[0, 1\) "
        rf"\({field} recorded in meta\.json\)"
    )
    with pytest.raises(ShardFormatError, match=pattern):
        next(iter(ShardSet.open(shards / "robot")))


def test_training_takes_the_codebook_from_the_shards(smoke, shards):
    """A pretokenized dataset made with a 64-code VQ model trains outside the smoke recipe (not Emu3's 32768)."""
    assert ShardSet.open(shards / "robot").vq_codebook_size == 64
    assert ShardSet.open(shards / "human").vq_codebook_size is None  # no camera views
    pretokenized = dict(
        shard_dir=shards, mixture="cpu_smoke",
        action_tokenizer_path=smoke.action_tokenizer, text_tokenizer_path=smoke.text_tokenizer,
    )  # fmt: skip
    d = prepare_data(**pretokenized)
    assert d.codebook_size == 64
    layout = ImageLayout.from_tokenizer(d.text_tokenizer, d.codebook_size)
    ep = next(iter(ShardSet.open(shards / "robot")))
    ids, _ = layout.view_tokens(ep.frames[0].views[0])
    assert ids.max() < layout.visual_offset + 64
    with pytest.raises(ValueError, match="64-code VQ model"):
        prepare_data(**pretokenized, codebook_size=32768)
    # Two sets made with VQ models of different sizes cannot be mixed.
    shutil.copytree(shards / "robot", shards / "robot2")
    meta = json.loads((shards / "robot2" / "meta.json").read_text())
    (shards / "robot2" / "meta.json").write_text(json.dumps(meta | {"vq_codebook_size": 128}))
    both = Mixture(
        "two_vq", (MixtureSource("robot", "robot/shard-*.tar", 1), MixtureSource("robot", "robot2/*.tar", 1))
    )
    with pytest.raises(ShardFormatError, match=r"different sizes 64 \(.*robot\), 128 \(.*robot2\)"):
        vq_codebook_size(both, shards)


# --------------------------------------------------------------------------------------------- load errors


def corrupt_member(tar: Path, i: int, ext: str, garbage: bytes) -> None:
    reader = ShardReader(tar, verify=False)
    offset, size = reader.index[i][1][ext]
    data = bytearray(tar.read_bytes())
    data[offset : offset + len(garbage)] = garbage[:size]
    tar.write_bytes(bytes(data))


def test_corrupt_members_name_shard_key_and_member(smoke, shards):
    tar = shards / "robot" / "shard-000000.tar"
    corrupt_member(tar, 1, "json", b"{garbage")
    corrupt_member(tar, 2, "vq.npy", b"NOTNUMPY")
    where = re.escape(str(tar))
    with pytest.raises(
        ShardFormatError, match=rf"{where} sample 1 \('e000000001'\): member 'json' is not readable JSON"
    ):
        ShardReader(tar, verify=False)[1]
    with pytest.raises(
        ShardFormatError, match=rf"{where} sample 2 \('e000000002'\): member 'vq\.npy' is not a readable"
    ):
        ShardReader(tar, verify=False)[2]
    with pytest.raises(
        ShardFormatError, match=r"sample 1 \('e000000001'\): member 'json' does not match its crc32"
    ):
        ShardReader(tar)[1]
    with pytest.raises(ShardFormatError, match=r"member 'action_ids\.npy' is not a readable \.npy array"):
        decode_episode(ShardReader(tar, verify=False).read_raw(0) | {"action_ids.npy": b"\x93NUMPY\x01\x00"})
    with pytest.raises(ShardFormatError, match=r"sample is missing member 'json'"):
        decode_episode({})


def test_corrupt_manifest_and_journals_name_the_file(
    smoke, smoke_specs, smoke_episodes, smoke_tokenizers, shards
):
    robot = shards / "robot"
    meta_text = (robot / "meta.json").read_text()
    (robot / "meta.json").write_text(meta_text[: len(meta_text) // 2])  # cut in half
    with pytest.raises(ShardFormatError, match=rf"{re.escape(str(robot / 'meta.json'))}: shard set manifest is not "
                       "readable JSON"):  # fmt: skip
        ShardSet.open(robot)
    (robot / "meta.json").write_text(
        json.dumps(json.loads(meta_text) | {"format": "omnisat-train/tokenized-episode-shards/1"})
    )
    with pytest.raises(ShardFormatError, match=r"meta\.json: shard format .*/1' has no sample checksums.*re-run "
                       r"pretokenization"):  # fmt: skip
        ShardSet.open(robot)
    (robot / "meta.json").write_text(meta_text)

    journal = robot / "shard-000001.json"
    journal.write_bytes(b"\x00\xff" + journal.read_bytes()[2:])  # a flipped first byte
    named = rf"{re.escape(str(journal))}: shard journal is not readable JSON"
    with pytest.raises(ShardFormatError, match=named):
        list(ShardSet.open(robot))
    sources = [SourceIndex(s, shards) for s in MIX.sources]
    with pytest.raises(ShardFormatError, match=named):
        split_holdout(sources, 1)
    with pytest.raises(ShardFormatError, match=named):
        estimate_steps_per_epoch(sources, [], rows_per_step=1, seq_len=2048)
    with pytest.raises(ShardFormatError, match=named):  # a resumed pretokenization
        pretokenize_embodiment(smoke_specs["robot"], smoke_tokenizers, shards, episodes=smoke_episodes["robot"],
                               episodes_per_shard=4, progress=False)  # fmt: skip

    # A format-1 journal (no checksums) under a format-2 manifest: refused by the set's readers.
    entry = json.loads((robot / "shard-000002.json").read_text())
    for e in entry["episodes"]:
        del e["checksums"]
    (robot / "shard-000002.json").write_text(json.dumps(entry))
    with pytest.raises(
        ShardFormatError, match=r"shard-000002\.json: no sample checksums .*re-run pretokenization"
    ):
        ShardSet.open(robot).reader(robot / "shard-000002.tar")[0]

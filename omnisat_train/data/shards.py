"""Webdataset tar shards of :class:`~omnisat_train.core.records.TokenizedEpisode`: one shard set per embodiment.

A shard set is a folder::

    <root>/<embodiment>/
        shard-000000.tar     webdataset samples, one per episode (members: :mod:`omnisat_train.data.shard_format`)
        shard-000000.json    the shard's journal entry: written after the tar, it marks the shard as done and
                             holds the shard index (per sample: key, episode id, token counts, member checksums)
        ...
        meta.json            the set: format, embodiment spec, action tokenizer content hash, id ranges (VQ
                             codebook, action and text vocab sizes), counts, shard list
        norm_stats.json      normalization stats the action tokenizer was checked against
        report.json          skipped (bad) episodes with their reasons

This module writes one tar (:func:`write_shard`), reads one with random access verified against its journal
(:class:`ShardReader`), and opens a finalized set (:class:`ShardSet`). Tars are written with a fixed mtime, so the
same episodes give byte-identical shards (which is what the resume test checks), and atomically (temp file +
rename), so a killed writer never leaves a truncated shard behind under the final name.
"""

from __future__ import annotations

import logging
import os
import tarfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import webdataset as wds

from omnisat_train.atomic import atomic_file
from omnisat_train.core.records import TokenizedEpisode
from omnisat_train.data.shard_format import (
    CHECKSUM,
    ID_LIMIT_FIELDS,
    OLD_FORMATS,
    SHARD_FORMAT,
    ShardFormatError,
    decode_episode,
    encode_episode,
    journal_path,
    member_checksum,
    read_journal,
    read_json,
)

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- one shard


def write_shard(path: str | Path, samples: Iterable[tuple[str, TokenizedEpisode]]) -> list[dict[str, Any]]:
    """Write ``(key, episode)`` pairs to one tar shard, atomically; returns its index, one entry per sample in
    write order: ``{"key", "checksums": {member: CRC-32 as 8 hex digits}}`` (what the shard journal stores)."""
    path = Path(path)
    index = []
    with atomic_file(path) as f:
        # mtime=0: byte-identical shards for identical content; encoder=False: members are already bytes.
        with wds.TarWriter(f, encoder=False, mtime=0) as writer:
            for key, ep in samples:
                sample = encode_episode(ep, key)
                writer.write(sample)
                sums = {ext: f"{member_checksum(b):08x}" for ext, b in sample.items() if ext != "__key__"}
                index.append({"key": key, "checksums": sums})
        keys = [e["key"] for e in index]
        if len(set(keys)) != len(keys):
            raise ValueError(f"{path}: duplicate sample keys")
    return index


class ShardReader:
    """Random access to the samples of one tar shard, verified against its journal's checksums.

    The index (key -> member offsets) is built from the tar headers on first use, together with the expected
    checksum of every member from the shard journal (``shard-XXXXXX.json`` beside the tar); reads are a seek, a
    read and a CRC-32 per member. ``verify``: True requires the journal's checksums (what a shard set's readers do),
    None uses them when the journal is there (a bare tar reads unverified), False skips them. ``id_limits``
    range-checks the ids on decode. The file is (re)opened lazily per process, so a reader created before a
    DataLoader forks its workers is safe to use in each of them.
    """

    def __init__(
        self, path: str | Path, *, verify: bool | None = None, id_limits: dict[str, int | None] | None = None
    ) -> None:
        self.path = Path(path)
        self.verify, self.id_limits = verify, dict(id_limits or {})
        self._index: list[tuple[str, dict[str, tuple[int, int]]]] | None = None
        self._checksums: list[dict[str, int]] | None = None
        self._file = None
        self._pid = -1

    def _build_index(self) -> list[tuple[str, dict[str, tuple[int, int]]]]:
        groups: dict[str, dict[str, tuple[int, int]]] = {}
        try:
            size = self.path.stat().st_size
            with tarfile.open(self.path, "r:") as tar:
                for m in tar:
                    if not m.isfile():
                        continue
                    if m.offset_data + m.size > size:
                        raise ShardFormatError(f"{self.path}: truncated inside member {m.name!r}")
                    key, _, ext = m.name.rpartition("/")[2].partition(".")
                    groups.setdefault(key, {})[ext] = (m.offset_data, m.size)
        except FileNotFoundError:
            raise ShardFormatError(f"{self.path}: shard is missing") from None
        except (tarfile.TarError, OSError) as e:
            raise ShardFormatError(f"{self.path}: not a readable tar shard ({e})") from e
        index = list(groups.items())
        self._checksums = self._load_checksums(index)
        return index

    def _load_checksums(
        self, index: list[tuple[str, dict[str, tuple[int, int]]]]
    ) -> list[dict[str, int]] | None:
        """Expected member checksums, aligned with ``index``; checks the tar holds exactly the journal's samples."""
        journal = journal_path(self.path)
        if self.verify is False or (self.verify is None and not journal.is_file()):
            return None
        entries = read_journal(journal)["episodes"]
        if not all("checksums" in e and "key" in e for e in entries):
            if self.verify is None:
                log.warning("%s: journal has no checksums (format 1); reading unverified", journal)
                return None
            raise ShardFormatError(
                f"{journal}: no sample checksums (written by an older pretokenize, shard format 1); "
                "re-run pretokenization (recipes/pretokenize.py) into a fresh folder"
            )
        if len(entries) != len(index):  # a tar cut between samples still parses: count them
            raise ShardFormatError(
                f"{self.path}: {len(index)} samples, its journal {journal.name} lists {len(entries)}"
            )
        checksums = []
        for (key, members), e in zip(index, entries):
            if e["key"] != key:
                raise ShardFormatError(
                    f"{self.path}: sample {key!r} where its journal {journal.name} has {e['key']!r}"
                )
            sums = e["checksums"]
            if not isinstance(sums, dict) or set(sums) != set(members):
                raise ShardFormatError(
                    f"{self.path} sample {key!r}: members {sorted(members)}, its journal lists {sums!r}"
                )
            try:
                checksums.append({ext: int(h, 16) for ext, h in sums.items()})
            except (TypeError, ValueError):
                raise ShardFormatError(f"{journal}: sample {key!r} has a malformed checksum") from None
        return checksums

    @property
    def index(self) -> list[tuple[str, dict[str, tuple[int, int]]]]:
        if self._index is None:
            self._index = self._build_index()
        return self._index

    @property
    def keys(self) -> list[str]:
        return [k for k, _ in self.index]

    def __len__(self) -> int:
        return len(self.index)

    def _fh(self):
        if self._file is None or self._pid != os.getpid():
            self._file = open(self.path, "rb")  # noqa: SIM115 - kept open across reads, closed in close()
            self._pid = os.getpid()
        return self._file

    def read_raw(self, i: int) -> dict[str, bytes]:
        """Member bytes of sample ``i`` (extension -> bytes), each checked against its journal checksum."""
        key, members = self.index[i]
        expected = self._checksums[i] if self._checksums is not None else None
        fh = self._fh()
        out = {}
        for ext, (offset, size) in members.items():
            fh.seek(offset)
            data = out[ext] = fh.read(size)
            if len(data) != size:
                raise ShardFormatError(f"{self.path} sample {i} ({key!r}): member {ext!r} truncated")
            if expected is not None and member_checksum(data) != expected[ext]:
                raise ShardFormatError(
                    f"{self.path} sample {i} ({key!r}): member {ext!r} does not match its {CHECKSUM} checksum in "
                    f"{journal_path(self.path).name}: the shard is corrupt (restore it, or delete it and its "
                    "journal and re-run pretokenization to rewrite it)"
                )
        return out

    def __getitem__(self, i: int) -> TokenizedEpisode:
        raw = self.read_raw(i)
        try:
            return decode_episode(raw, self.id_limits)
        except ShardFormatError as e:
            raise ShardFormatError(f"{self.path} sample {i} ({self.index[i][0]!r}): {e}") from None

    def __iter__(self) -> Iterator[TokenizedEpisode]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __getstate__(self) -> dict:
        # Pickled into DataLoader workers: send the index, not an open file.
        return {**self.__dict__, "_file": None, "_pid": -1}


def read_shard(path: str | Path) -> list[TokenizedEpisode]:
    """All episodes of one shard, in write order."""
    reader = ShardReader(path)
    try:
        return list(reader)
    finally:
        reader.close()


# --------------------------------------------------------------------------------------------- a shard set


@dataclass(frozen=True)
class ShardEntry:
    path: Path
    num_samples: int


@dataclass
class ShardSet:
    """A finalized shard set (one embodiment): its metadata and shard list, validated on open."""

    root: Path
    meta: dict[str, Any]

    @classmethod
    def open(
        cls,
        root: str | Path,
        *,
        expect_content_hash: str | None = None,
        expect_embodiment: str | None = None,
    ) -> ShardSet:
        """Open ``root`` (which holds ``meta.json``); raise :class:`ShardFormatError` on any mismatch."""
        root = Path(root)
        meta_path = root / "meta.json"
        if not meta_path.is_file():
            pending = sorted(p.name for p in root.glob("shard-*.json")) if root.is_dir() else []
            hint = (
                f" ({len(pending)} shard journal entries found: pretokenization unfinished?)"
                if pending
                else ""
            )
            raise ShardFormatError(f"{root}: no meta.json, not a finalized shard set{hint}")
        meta = read_json(meta_path, "shard set manifest")
        if meta.get("format") in OLD_FORMATS:
            raise ShardFormatError(
                f"{meta_path}: shard format {meta['format']!r} has no sample checksums or id ranges; "
                f"re-run pretokenization (recipes/pretokenize.py) into a fresh folder to get {SHARD_FORMAT!r}"
            )
        if meta.get("format") != SHARD_FORMAT:
            raise ShardFormatError(
                f"{meta_path}: format {meta.get('format')!r}, this reader expects {SHARD_FORMAT!r}"
            )
        need = {"embodiment", "action_tokenizer_hash", "shards", *ID_LIMIT_FIELDS.values()}
        missing = need - set(meta)
        if missing:
            raise ShardFormatError(f"{meta_path}: shard set manifest lacks {sorted(missing)}")
        if not isinstance(meta["shards"], list) or not all(
            isinstance(s, dict) and {"file", "num_samples"} <= set(s) for s in meta["shards"]
        ):
            raise ShardFormatError(f"{meta_path}: 'shards' must be a list of {{file, num_samples}} entries")
        for name in ID_LIMIT_FIELDS.values():
            v = meta[name]
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ShardFormatError(f"{meta_path}: {name} must be a positive integer or null, got {v!r}")
        if expect_embodiment is not None and meta["embodiment"] != expect_embodiment:
            raise ShardFormatError(
                f"{root}: holds embodiment {meta['embodiment']!r}, expected {expect_embodiment!r}"
            )
        if expect_content_hash is not None and meta["action_tokenizer_hash"] != expect_content_hash:
            raise ShardFormatError(
                f"{root}: action ids were made by tokenizer {meta['action_tokenizer_hash']}, "
                f"but the model's tokenizer is {expect_content_hash}; re-run pretokenization"
            )
        for s in meta["shards"]:
            if not (root / s["file"]).is_file():
                raise ShardFormatError(f"{root}: shard {s['file']} listed in meta.json is missing")
        return cls(root=root, meta=meta)

    @property
    def embodiment(self) -> str:
        return self.meta["embodiment"]

    @property
    def content_hash(self) -> str:
        """Content hash of the action tokenizer that produced the action ids."""
        return self.meta["action_tokenizer_hash"]

    @property
    def vq_codebook_size(self) -> int | None:
        """Codes of the VQ model that made the grids (None: pretokenized without one)."""
        return self.meta["vq_codebook_size"]

    @property
    def id_limits(self) -> dict[str, int | None]:
        """Member -> id bound recorded at pretokenization (what :func:`decode_episode` range-checks)."""
        return {ext: self.meta[name] for ext, name in ID_LIMIT_FIELDS.items()}

    @property
    def shards(self) -> list[ShardEntry]:
        return [ShardEntry(self.root / s["file"], int(s["num_samples"])) for s in self.meta["shards"]]

    @property
    def num_samples(self) -> int:
        return sum(s.num_samples for s in self.shards)

    def reader(self, path: str | Path) -> ShardReader:
        """A reader of one of this set's tars that verifies checksums and id ranges."""
        return ShardReader(path, verify=True, id_limits=self.id_limits)

    def __iter__(self) -> Iterator[TokenizedEpisode]:
        for entry in self.shards:
            reader = self.reader(entry.path)
            if len(reader) != entry.num_samples:
                raise ShardFormatError(
                    f"{entry.path}: {len(reader)} samples, meta.json lists {entry.num_samples}"
                )
            yield from reader
            reader.close()

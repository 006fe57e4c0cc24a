"""One run per run directory: an exclusive lock held for the life of the run.

Two runs writing one directory interleave their metrics and overwrite each other's checkpoints, and a
``--resume`` started while the first run still trains would resume from a checkpoint that is about to be
superseded. The main process takes a ``flock`` on ``<run>/.lock`` before reading or writing anything there; a
second run gets :class:`RunDirectoryInUse` naming the holder (pid, host, start time), written into the lock file.

``flock`` is released by the kernel when the holder dies (kill -9 included), so a crashed run never leaves a
stale lock behind. It is advisory and per host: on a shared filesystem that does not implement it across nodes
(some NFS setups) two nodes could both take it; one launcher per run directory is still the rule there.
(``filelock`` does the same but cannot report who holds the lock, which is the useful part of the error.)
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

LOCK_FILE = ".lock"


class RunDirectoryInUse(FileExistsError):
    """Another live process holds the run directory."""


class RunLock:
    """``with RunLock(run_dir):`` -- raises :class:`RunDirectoryInUse` if another process holds it."""

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.path = Path(run_dir) / LOCK_FILE
        self._file: Any = None  # a file object, so a lock never released explicitly is dropped when collected

    @property
    def held(self) -> bool:
        return self._file is not None

    def acquire(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+b")  # noqa: SIM115 (held open for the run's lifetime)
        fd = f.fileno()
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            f.close()
            raise RunDirectoryInUse(
                f"{self.path.parent} is in use by another run ({holder}); wait for it to finish, stop it, or pass "
                "--run_name NAME to start a separate run"
            ) from None
        # Ours: record who holds it (truncate first: a previous holder's longer record must not show through).
        os.ftruncate(fd, 0)
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since_unix": round(time.time(), 3)}
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._file = f
        return self

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing drops the flock; the file stays (deleting it would race a new holder)
            self._file = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return f"pid {info['pid']} on host {info['host']}, since {time.ctime(info['since_unix'])}"
    except (ValueError, KeyError, TypeError):
        return "holder unknown: the lock file has no readable record yet"


def lock_run_directory(run_dir: str | os.PathLike, accelerator: Any) -> RunLock:
    """The main process locks ``run_dir``; every rank raises :class:`RunDirectoryInUse` together if another run
    holds it (the others must not go on into a barrier rank 0 never reaches)."""

    lock, error = RunLock(run_dir), None
    if accelerator.is_main_process:
        try:
            lock.acquire()
        except RunDirectoryInUse as e:
            error = e
    from omnisat_train.training.distributed import any_rank

    if any_rank(accelerator, error is not None):
        raise error or RunDirectoryInUse(f"{run_dir} is in use by another run (see rank 0's error)")
    return lock

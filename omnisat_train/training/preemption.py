"""Preemption: SIGTERM / SIGUSR1 become a flag the training loop checks at a step boundary."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterable
from typing import Any

#: Exit status after a signal-triggered checkpoint (EX_TEMPFAIL): launch/slurm_emu3_8b.sh requeues on it.
PREEMPTED_EXIT_CODE = 75


class PreemptionHandler:
    """Turns SIGTERM / SIGUSR1 (what Slurm sends before a time limit or preemption) into a flag the loop checks
    at a step boundary: write a checkpoint, exit with :data:`PREEMPTED_EXIT_CODE`.

        with PreemptionHandler() as preempt:
            for step in ...:
                train_step(...)
                if preempt.should_stop(accelerator):   # all ranks agree, so they stop on the same step
                    save_checkpoint(...); raise SystemExit(PREEMPTED_EXIT_CODE)

    The handler only sets attributes (nothing else is safe inside a signal handler); previous handlers come back
    on exit. Install it in the main thread.
    """

    def __init__(self, signals: Iterable[int] = (signal.SIGTERM, signal.SIGUSR1)) -> None:
        self.signals = tuple(signals)
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.received is not None

    @property
    def signal_name(self) -> str | None:
        return signal.Signals(self.received).name if self.received is not None else None

    def install(self) -> PreemptionHandler:
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("PreemptionHandler must be installed from the main thread")
        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def uninstall(self) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()

    def _handle(self, signum: int, frame: Any) -> None:
        if self.received is None:
            self.received = signum

    def should_stop(self, accelerator: Any = None) -> bool:
        """True if any rank got a signal (one tiny all-reduce when there are several ranks)."""
        if accelerator is None:
            return self.requested
        from omnisat_train.training.distributed import any_rank

        return any_rank(accelerator, self.requested)

    def __enter__(self) -> PreemptionHandler:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.uninstall()

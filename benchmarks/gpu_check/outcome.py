"""How a part reports: cases guarded one by one, each ``ok``, ``failed`` (with the error) or ``skipped`` (with the
reason), and a part's status derived from its cases. A failure never hides the cases after it."""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from typing import Any

OK, FAILED, SKIPPED = "ok", "failed", "skipped"


class Skip(Exception):
    """This case cannot run here (no CUDA, a package missing, out of time): recorded as skipped with the reason."""


class CheckFailed(Exception):
    """The case ran and its check did not hold; ``details`` are recorded with the error."""

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.details = details


def error_text(exc: BaseException, frames: int = 6) -> str:
    """``Type: message`` and the innermost frames (enough to find the line, short enough for a JSON report)."""
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
    return "".join(tb[-frames:]).strip()


def guarded(name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Run one case: ``{"name", "status", "seconds", "error" | "reason", **details}``; never raises
    (except KeyboardInterrupt)."""
    t0 = time.perf_counter()
    record: dict[str, Any] = {"name": name}
    try:
        record.update(fn())
        record["status"] = OK
    except Skip as e:
        record.update(status=SKIPPED, reason=str(e))
    except CheckFailed as e:
        record.update(e.details)
        record.update(status=FAILED, error=str(e))
    except Exception as e:
        record.update(status=FAILED, error=error_text(e))
    record["seconds"] = round(time.perf_counter() - t0, 2)
    return record


def overall(cases: list[dict[str, Any]]) -> str:
    """failed if any case failed, skipped if every case was skipped, else ok."""
    statuses = {c["status"] for c in cases}
    if FAILED in statuses:
        return FAILED
    if statuses <= {SKIPPED}:
        return SKIPPED
    return OK


class Deadline:
    """A part's remaining time: cases that would not finish in it are skipped instead of cut off."""

    def __init__(self, seconds: float) -> None:
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return self.end - time.monotonic()

    def require(self, seconds: float, what: str) -> None:
        """Skip ``what`` unless ``seconds`` are left."""
        if self.left() < seconds:
            raise Skip(f"time budget: {what} needs ~{seconds:.0f} s, {max(0.0, self.left()):.0f} s left")

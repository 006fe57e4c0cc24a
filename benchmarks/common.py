"""What every benchmark writes: where results go, what they were measured on, and the files themselves.

A benchmark takes a :class:`RunInfo` when it starts (the code it imported, the machine's load), puts
:meth:`RunInfo.metadata` into its result, and hands the result and its markdown table to :func:`write_results`, which
writes ``<name>.json`` and ``<name>.md`` atomically (a reader, or a run killed half-way, sees the old file or the new
one, never a prefix). Figures go through :func:`save_figure` for the same reason.
"""

from __future__ import annotations

import io
import json
import os
import platform
import subprocess
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from omnisat_train.atomic import atomic_write_bytes, atomic_write_text

#: Where results go unless a benchmark is told otherwise (``--out``).
RESULTS = Path(__file__).resolve().parent / "results"


def load_average() -> list[float] | None:
    """The 1/5/15-minute load averages (``None`` where the OS has none): a shared machine's load moves timings."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def git_state() -> dict[str, Any]:
    """The commit of this checkout, and which tracked files differ from it (work in progress measured with it)."""

    def git(*args: str) -> str:
        try:
            out = subprocess.run(
                ["git", *args], capture_output=True, text=True, check=True, cwd=RESULTS.parent
            )
        except (OSError, subprocess.CalledProcessError):
            return ""  # not a git checkout (an unpacked release), or no git
        return out.stdout.rstrip("\n")

    modified = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]
    return {"commit": git("rev-parse", "HEAD").strip(), "modified": modified}


@dataclass(frozen=True)
class RunInfo:
    """What a benchmark records about its own run, taken when it starts."""

    timestamp: str
    """Start time, ISO 8601 in UTC."""
    code: dict[str, Any]
    """:func:`git_state` at the start: what this process imported (others may commit while it runs)."""
    load_average_start: list[float] | None
    """:func:`load_average` at the start."""

    @classmethod
    def start(cls) -> RunInfo:
        return cls(datetime.now(timezone.utc).isoformat(timespec="seconds"), git_state(), load_average())

    def metadata(self) -> dict[str, Any]:
        """``timestamp``, ``code`` (commit, modified files) and ``machine`` (CPUs, versions, load at start and now),
        the top-level keys every benchmark's JSON carries."""
        import torch

        return {
            "timestamp": self.timestamp,
            "code": self.code,
            "machine": {
                "cpus": os.cpu_count(),
                "processor": platform.processor() or platform.machine(),
                "python": platform.python_version(),
                "torch": torch.__version__,
                "load_average_start": self.load_average_start,
                "load_average_end": load_average(),
            },
        }


def write_results(out_dir: Path, name: str, result: Any, table_md: str) -> tuple[Path, Path]:
    """Write ``result`` as ``<out_dir>/<name>.json`` and ``table_md`` as ``<name>.md``, each atomically."""
    json_path = atomic_write_text(out_dir / f"{name}.json", json.dumps(result, indent=1) + "\n")
    md_path = atomic_write_text(
        out_dir / f"{name}.md", table_md if table_md.endswith("\n") else table_md + "\n"
    )
    return json_path, md_path


def save_figure(fig: Any, path: Path, *, dpi: int) -> Path:
    """Save a matplotlib figure as PNG, atomically (rendered in memory, then renamed into place), and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (benchmarks write files; no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt

"""``accelerate launch`` that survives preemption: the trainer's exit status reaches the caller, and a SIGTERM
gives the trainer the time to checkpoint.

    python -m omnisat_train.training.launcher [accelerate launch options] recipes/emu3_finetune.py [overrides]

Plain ``accelerate launch`` loses a preemption in two ways (measured with accelerate 1.16):

* On SIGTERM it terminates its whole process tree at once -- the trainer *and* the trainer's wandb service --
  and SIGKILLs whatever is left 5 s later. A process-group SIGTERM (``scancel``, ``docker stop``, ``kill -TERM
  -- -PGID``) therefore reaches accelerate too, and the checkpoint has 5 s.
* It turns any non-zero exit of the trainer into its own: 75 ("checkpointed, requeue me") comes out as 1, or as
  143 after a SIGTERM, so a requeue-on-75 rule never fires.

This wrapper runs ``accelerate launch`` in a session of its own, so a signal to the caller's process group
reaches only the wrapper, and forwards SIGTERM / SIGUSR1 / SIGINT to accelerate's children -- the training
processes -- and not to accelerate. The trainer finishes its step, writes the checkpoint (wandb still running)
and writes its intended exit status into the file named by ``OMNISAT_TRAIN_EXIT_FILE``; the wrapper exits with
that status, whatever accelerate made of it. The grace period is then the cluster's, not accelerate's.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from omnisat_train.atomic import atomic_write_text

#: The trainer writes the exit status it means into this file when the variable is set.
EXIT_FILE_ENV = "OMNISAT_TRAIN_EXIT_FILE"
FORWARDED = (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)


def report_exit_status(code: int) -> None:
    """Called by the recipe as it returns: record ``code`` for :func:`launch` (a no-op when not under it)."""
    path = os.environ.get(EXIT_FILE_ENV)
    if path and int(os.environ.get("RANK", "0")) == 0:
        atomic_write_text(path, f"{int(code)}\n")


def launch(accelerate_args: Sequence[str]) -> int:
    """Run ``accelerate launch *accelerate_args`` as described above; returns the exit status to use."""
    import psutil  # accelerate's own dependency

    with tempfile.TemporaryDirectory(prefix="omnisat-launch-") as tmp:
        exit_file = Path(tmp) / "exit_status"
        env = {**os.environ, EXIT_FILE_ENV: str(exit_file)}
        cmd = [sys.executable, "-m", "accelerate.commands.launch", *accelerate_args]
        proc = subprocess.Popen(cmd, env=env, start_new_session=True)
        agent = psutil.Process(proc.pid)

        def forward(signum: int, frame: object) -> None:
            # The training processes, not accelerate: it would terminate the tree and SIGKILL it 5 s later.
            for child in agent.children():
                with contextlib.suppress(psutil.NoSuchProcess):
                    child.send_signal(signum)

        previous = {sig: signal.signal(sig, forward) for sig in FORWARDED}
        try:
            rc = proc.wait()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if exit_file.is_file():
            return int(exit_file.read_text().strip())
        return rc


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if args else 2
    return launch(args)


if __name__ == "__main__":
    sys.exit(main())

"""Fine-tune Emu3 into a VLA policy with OmniSAT action tokens. With no arguments: the CPU smoke run.

    accelerate launch recipes/emu3_finetune.py                                   # cpu_smoke, bundled real data
    accelerate launch --config_file launch/accelerate_8gpu_zero2.yaml recipes/emu3_finetune.py --config emu3_8b
    torchrun --nproc_per_node 2 recipes/emu3_finetune.py --distributed.expected_world_size 2   # 2 CPU ranks
    python recipes/emu3_finetune.py --help                                       # every field, documented
    python -m omnisat_train.training.launcher recipes/emu3_finetune.py          # accelerate launch, preemptible

Exit status: 0 when the run completed, 75 after a SIGTERM/SIGUSR1 checkpoint (requeue with ``--resume``), 1 when
it stopped on non-finite losses (a checkpoint of the last good weights is written first), 2 when the run directory
already holds another run or another run is using it (``--resume`` continues a stopped one). ``accelerate launch``
reports every non-zero status as 1 (143 after a SIGTERM) and gives a SIGTERM'd trainer 5 s: launch through
``python -m omnisat_train.training.launcher`` (same arguments) where requeue-on-75 matters.
"""

import logging
import sys

import torch

from omnisat_train.smoke.prepare import with_smoke_data
from omnisat_train.training.launcher import report_exit_status
from omnisat_train.training.preemption import PREEMPTED_EXIT_CODE
from omnisat_train.training.registry import parse_cli
from omnisat_train.training.trainer import train


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = parse_cli()
        # The CPU smoke run: build (or reuse) its shards first; the trainer only reads shards.
        if cfg.data.build_smoke_data:
            cfg = with_smoke_data(cfg)
        result = train(cfg)
    except FileExistsError as e:  # the run directory holds or runs another run: say what to do, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        # A gloo group left for the interpreter to destroy can abort a rank at exit once its peer is gone.
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return {"completed": 0, "preempted": PREEMPTED_EXIT_CODE}.get(result.status, 1)


if __name__ == "__main__":
    code = main()
    report_exit_status(code)
    sys.exit(code)

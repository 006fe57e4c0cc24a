#!/usr/bin/env bash
# Two CPU ranks over gloo: the commands measured to work (launch/README.md lists the ones that silently don't).
#   bash launch/cpu_2rank.sh ddp   [recipe overrides]     # DDP (MULTI_CPU)
#   bash launch/cpu_2rank.sh zero2 [recipe overrides]     # DeepSpeed ZeRO-2, bf16
#   bash launch/cpu_2rank.sh zero3 [recipe overrides]     # DeepSpeed ZeRO-3, bf16
# SCRIPT=launch/check_launch.py bash launch/cpu_2rank.sh zero2   checks the launch with 2 tiny training steps.
# The first DeepSpeed run JIT-compiles its shared-memory op (~30 s-2 min on 2 cores; cached afterwards).
set -euo pipefail
cd "$(dirname "$0")/.."
mode=${1:-ddp}
shift || true
SCRIPT=${SCRIPT:-recipes/emu3_finetune.py}
export DS_ACCELERATOR=cpu
unset ACCELERATE_USE_CPU  # with DeepSpeed it would silently turn the engine into DDP
case "$mode" in
    ddp)
        exec torchrun --standalone --nproc_per_node 2 "$SCRIPT" --distributed.expected_world_size 2 "$@" ;;
    zero2 | zero3)
        exec torchrun --standalone --nproc_per_node 2 "$SCRIPT" --distributed.expected_world_size 2 \
            --distributed.deepspeed_config "launch/ds_${mode}.json" --train.mixed_precision bf16 "$@" ;;
    *)
        echo "usage: $0 ddp|zero2|zero3 [recipe overrides]" >&2
        exit 2 ;;
esac

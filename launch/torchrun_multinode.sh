#!/usr/bin/env bash
# Emu3 8.5B on several nodes without Slurm: run this on every node, same MASTER_ADDR (node 0), its own NODE_RANK.
#   NNODES=2 NODE_RANK=0 MASTER_ADDR=10.0.0.1 bash launch/torchrun_multinode.sh [recipe overrides]
#   NNODES=2 NODE_RANK=1 MASTER_ADDR=10.0.0.1 bash launch/torchrun_multinode.sh [recipe overrides]
# The recipe builds the DeepSpeed plugin from the JSON itself (--distributed.deepspeed_config). The accelerate
# equivalent is launch/accelerate_multinode_zero3.yaml. SIGTERM to torchrun reaches every rank as SIGTERM; the
# recipe checkpoints and exits, but torchrun SIGKILLs ranks 30 s later, so prefer Slurm's early --signal
# (launch/slurm_emu3_8b.sh) where the checkpoint takes longer than that.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${MASTER_ADDR:?set MASTER_ADDR to the address of node 0}" "${NODE_RANK:?set NODE_RANK (0 on node 0)}"
NNODES=${NNODES:-2}
GPUS_PER_NODE=${GPUS_PER_NODE:-8}
ZERO=${ZERO:-3}
exec torchrun --nnodes "$NNODES" --nproc_per_node "$GPUS_PER_NODE" --node_rank "$NODE_RANK" \
    --master_addr "$MASTER_ADDR" --master_port "${MASTER_PORT:-29500}" \
    recipes/emu3_finetune.py --config emu3_8b --distributed.deepspeed_config "launch/ds_zero${ZERO}.json" \
    --distributed.expected_world_size "$((NNODES * GPUS_PER_NODE))" "$@"

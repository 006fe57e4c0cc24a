#!/usr/bin/env bash
# Emu3 8.5B fine-tune under Slurm: one task per GPU, so every rank is a direct child of slurmstepd and receives
# Slurm's signals itself (no launcher in between that would kill it after 30 s). Submit from the repo root:
#   sbatch launch/slurm_emu3_8b.sh [recipe overrides, e.g. --train.lr 1e-4]
#   sbatch --nodes=1 --export=ALL,ZERO=2 launch/slurm_emu3_8b.sh      # one node, ZeRO-2
# Memory per GPU (launch/README.md): ZeRO-3 on 2x8x80 GB ~8.5 GB of model state, ZeRO-2 on 1x8 ~32 GB.
#SBATCH --job-name=omnisat-emu3-8b
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=24:00:00
#SBATCH --signal=USR1@600
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=%x-%j.out
# --signal: 10 minutes before the time limit every rank gets SIGUSR1; the recipe's PreemptionHandler finishes the
# step, writes a checkpoint and exits with status 75. Preemption (SIGTERM, then SIGKILL after GraceTime) takes the
# same path. Status 75 requeues the job below; the requeued job resumes from the checkpoint (--resume).
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:?submit with sbatch from the repository root}"

export ZERO=${ZERO:-3}
MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | sed -n 1p)  # sed reads all: no SIGPIPE under pipefail
export MASTER_ADDR MASTER_PORT=${MASTER_PORT:-29500}
export OMP_NUM_THREADS=${SLURM_CPUS_PER_TASK:-8}
# Compute nodes often have no internet: log offline, `wandb sync runs/emu3_8b/wandb/offline-run-*` from a login node.
export WANDB_MODE=${WANDB_MODE:-offline}
# Every GPU of the node stays visible to every rank (NVLink P2P); a rank uses cuda:$LOCAL_RANK.

set +e
srun --kill-on-bad-exit=1 bash -c '
    export RANK=$SLURM_PROCID LOCAL_RANK=$SLURM_LOCALID WORLD_SIZE=$SLURM_NTASKS LOCAL_WORLD_SIZE=$SLURM_NTASKS_PER_NODE
    exec python recipes/emu3_finetune.py --config emu3_8b \
        --distributed.deepspeed_config "launch/ds_zero${ZERO}.json" \
        --distributed.expected_world_size "$SLURM_NTASKS" --resume "$@"' bash "$@"
status=$?
set -e
if [ "$status" -eq 75 ]; then
    echo "checkpointed on a signal: requeueing job $SLURM_JOB_ID"
    scontrol requeue "$SLURM_JOB_ID"
    exit 0
fi
exit "$status"

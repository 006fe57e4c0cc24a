#!/usr/bin/env bash
# The GPU validation in one command (benchmarks/gpu_check): packed attention, MFU, memory vs launch/README.md,
# DeepSpeed ZeRO resume, OmniSAT on CUDA. At most ~8 minutes on one H100; results in OUT/gpu_check.{json,md}
# and the whole log in OUT/gpu_check.log.
#
#   bash launch/gpu_check.sh OUT              # on the GPU machine (with the wheels of prepare_gpu_wheels.sh)
#   bash launch/gpu_check.sh OUT --dry-run    # here / CI: tiny sizes on CPU, the same code paths
#
# Carried wheels (WHEELS, default .whl) are installed with --no-deps into a separate folder put first on
# PYTHONPATH: the machine's own environment, its torch above all, is never touched. PYTHON picks the interpreter
# (default: python3; the device image's python3 holds its CUDA torch).
set -uo pipefail
cd "$(dirname "$0")/.."

OUT=${1:?usage: bash launch/gpu_check.sh OUT_DIR [--dry-run] [--parts a,b]}
shift
PY=${PYTHON:-python3}
WHEELS=${WHEELS:-.whl}
mkdir -p "$OUT"

if compgen -G "$WHEELS/*.whl" >/dev/null; then
  SITE=${GPU_CHECK_SITE:-/tmp/gpu_check_site}
  echo "[gpu_check.sh] installing $(ls "$WHEELS"/*.whl | wc -l) carried wheels into $SITE"
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" \
    "$WHEELS"/*.whl || { echo "[gpu_check.sh] wheel install failed" >&2; exit 3; }
  export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
fi

export PYTHONUNBUFFERED=1 WANDB_MODE=disabled HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
export DS_BUILD_OPS=0
"$PY" -m benchmarks.gpu_check --out "$OUT" "$@" 2>&1 | tee "$OUT/gpu_check.log"
exit "${PIPESTATUS[0]}"

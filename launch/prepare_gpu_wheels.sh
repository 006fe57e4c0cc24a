#!/usr/bin/env bash
# Wheels of the Python packages the GPU check needs and the GPU machine's image lacks (it has torch 2.11,
# transformers 5.17, accelerate 1.15, numpy, safetensors, tokenizers, pyyaml, filelock, einops, msgpack, ninja,
# psutil, py-cpuinfo, packaging, tqdm; nothing can be downloaded there). Run it here, once, from any directory:
#
#   bash launch/prepare_gpu_wheels.sh [DEST]     # default DEST: .whl (ignored through .git/info/exclude)
#   bash launch/prepare_gpu_wheels.sh --list     # print the pinned requirements, download nothing
#
# Then the device call carries DEST (`carry: [".whl"]`) and `bash launch/gpu_check.sh OUT` installs them.
#
# - Binary wheels for the device's interpreter (CPython 3.12, x86-64 manylinux), no dependencies resolved: every
#   package it needs is named here, at the version the CI stack (requirements-ci.txt) resolved.
# - deepspeed is published as an sdist only: `pip wheel` builds it into a pure-Python wheel (DS_BUILD_OPS=0, no
#   torch in the build environment, so no op is precompiled; the check needs none: client torch AdamW, and on
#   CUDA no shm op).
# - flash-attn is an sdist too, and building it needs CUDA and hours: it is not prepared. Drop a matching prebuilt
#   wheel (CPython 3.12, torch 2.11, CUDA 13, from the flash-attn releases) into DEST by hand and the check
#   measures the flash varlen path as well; without it that path is reported as skipped.
# - wandb and datasets are not needed (the check runs with wandb disabled and never reads HF datasets).
set -euo pipefail
cd "$(dirname "$0")/.."

# name==version, one per package; deepspeed's dependencies that the device lacks come first.
BINARY=(
  "hjson==3.1.0"
  "pydantic==2.14.4"
  "pydantic-core==2.50.5"
  "annotated-types==0.8.0"
  "typing-inspection==0.4.5"
  "typing-extensions==4.16.0"
  "webdataset==1.0.2"
  "braceexpand==0.1.7"
)
SDIST_ONLY=("deepspeed==0.19.8")

if [[ "${1:-}" == "--list" ]]; then
  printf '%s\n' "${BINARY[@]}" "${SDIST_ONLY[@]}"
  exit 0
fi

DEST=${1:-.whl}
PY=${PYTHON:-$( [[ -x .venv/bin/python ]] && echo .venv/bin/python || echo python3 )}
mkdir -p "$DEST"
if [[ "$DEST" == ".whl" ]] && ! grep -qxF "/.whl/" .git/info/exclude 2>/dev/null; then
  echo "/.whl/" >> .git/info/exclude   # local to this clone: the wheels never get committed
fi

"$PY" -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$DEST" "${BINARY[@]}"
DS_BUILD_OPS=0 "$PY" -m pip wheel --no-deps --no-binary deepspeed -w "$DEST" "${SDIST_ONLY[@]}"

# One version of each package: two would stop the device's install.
dupes=$(ls "$DEST"/*.whl | xargs -n1 basename | cut -d- -f1 | tr 'A-Z-' 'a-z_' | sort | uniq -d)
if [[ -n "$dupes" ]]; then
  echo "error: $DEST holds several versions of: $dupes" >&2
  exit 1
fi
ls -l "$DEST"
du -sh "$DEST"

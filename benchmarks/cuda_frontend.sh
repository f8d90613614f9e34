#!/usr/bin/env bash
# The learned frontend on a CUDA machine, one short command (about 5 minutes on one GPU):
#   bash benchmarks/cuda_frontend.sh            # JSON under $OUT if set, else benchmarks/results
# Runs benchmarks/frontend_speed.py --device cuda at 196x616 with random weights (speed and memory do not
# depend on the weights' values) for the default and cpu presets, float32 and bfloat16, and a 1000-frame
# memory run of the default preset. Each run prints its JSON line last and writes its own file.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
DEST=${OUT:-benchmarks/results}
mkdir -p "$DEST"
FRAMES=${FRAMES:-150}
bench() { "$PY" benchmarks/frontend_speed.py --device cuda --height 196 --width 616 "$@"; }
bench --config default --frames "$FRAMES" --out "$DEST/frontend_speed_default_cuda.json"
bench --config default --frames "$FRAMES" --set frontend.learned.dtype=bfloat16 --out "$DEST/frontend_speed_default_cuda_bf16.json"
bench --config cpu --frames "$FRAMES" --out "$DEST/frontend_speed_cpu_cuda.json"
bench --config default --memory --frames 1000 --out "$DEST/frontend_speed_default_cuda_memory.json"
echo "results in $DEST" >&2

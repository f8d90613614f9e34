#!/usr/bin/env bash
# Issue 7's "done when" figures and tool timings, to rerun on a quiet machine (numbers measured while other
# jobs shared the 2 cores are inflated).
#
#   bash benchmarks/tools.sh [OUT]          # OUT defaults to runs/bench-tools
#
# 1. eval-suite on the KITTI subset (2 trials) and the EuRoC head clip (2 trials, 2 processes): tables in
#    OUT/kitti/latest/table.md and OUT/euroc/latest/table.md
# 2. the demo (600-frame driving loop; kitti vs kitti_loop), then `dinovo export` of both formats for the
#    kitti run, timed.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/bench-tools}
DINOVO=.venv/bin/dinovo
SHARED=../shared/datasets

t() { local s=$(date +%s.%N); "$@"; echo "  [$(printf '%.1f' "$(echo "$(date +%s.%N) - $s" | bc)") s] $*" >&2; }

t $DINOVO eval-suite kitti "$SHARED/kitti_odometry_subset" --trials 2 --out "$OUT/kitti"
t $DINOVO eval-suite euroc "$SHARED/euroc_V1_01_easy_head" --trials 2 --jobs 2 --out "$OUT/euroc"
t $DINOVO demo --out "$OUT/demo"
RUN=$(readlink -f "$OUT/demo/runs/kitti/latest")
t $DINOVO export "$RUN" --format ply
t $DINOVO export "$RUN" --format colmap

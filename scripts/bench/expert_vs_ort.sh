#!/usr/bin/env bash
# Side by side, one run: the compact expert (resnet18 trunk + pool + heads, 1x3x120x160) in
# midmoe, f32 and int8 (criterion medians, and per-stage medians/minima of the bench's
# observed runs), against ONNX Runtime fp32 (whole run and per-stage node times) and
# PyTorch eager at the same thread count, rounds alternating so a busy shared machine hits
# all of them alike.
#   scripts/bench/expert_vs_ort.sh [ROUNDS=3] [PYTHON=/work/venv-torch/bin/python]
set -euo pipefail
cd "$(dirname "$0")/../.."
ROUNDS=${1:-3}
PY=${2:-/work/venv-torch/bin/python}
cargo bench -q --bench expert --no-run >/dev/null 2>&1
# criterion: "<name>  time: [low median high]" — the median in ms.
median_ms() { grep -A1 "$1" | grep "time:" | awk '{v=$4; u=$5; if (u=="µs") v/=1000; print v}'; }
for threads in 2 1; do
  for round in $(seq "$ROUNDS"); do
    env=(); [ "$threads" = 1 ] && env=(MIDMOE_THREADS=1)
    out=$(env "${env[@]}" cargo bench -q --bench expert -- --measurement-time 4 --warm-up-time 1 2>&1)
    f32=$(echo "$out" | median_ms compact_resnet18_f32)
    int8=$(echo "$out" | median_ms compact_resnet18_int8)
    echo "== threads $threads, round $round, load $(cut -d' ' -f1 /proc/loadavg): midmoe f32 $f32 ms, int8 $int8 ms"
    echo "$out" | grep "^stage" | sed 's/^/   /'
    "$PY" scripts/bench/ort_stages.py --threads "$threads" --iters 60 2>/dev/null | sed 's/^/   /'
    "$PY" scripts/bench/ort_resnet18.py --threads "$threads" --iters 150 --midmoe-ms "$f32" 2>/dev/null | tail -4
    echo "   int8: $int8 ms"
  done
done

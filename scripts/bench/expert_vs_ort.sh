#!/usr/bin/env bash
# Side by side: the compact expert (resnet18 trunk + pool + heads, 1x3x120x160) in midmoe,
# f32 and int8, against ONNX Runtime fp32 and PyTorch eager at the same thread count.
#
# The host is shared and noisy in bursts, so each round runs midmoe (its `wall` median of
# 100 whole runs, and per-stage medians) right before ONNX Runtime (median of 150 runs,
# and per-stage node times), and the ratio is taken per round; the summary is the median
# over rounds of each figure and of the per-round ratios.
#   scripts/bench/expert_vs_ort.sh [ROUNDS=3] [PYTHON=/work/venv-torch/bin/python]
set -euo pipefail
cd "$(dirname "$0")/../.."
ROUNDS=${1:-3}
PY=${2:-/work/venv-torch/bin/python}
cargo bench -q --bench expert --no-run >/dev/null 2>&1
summary=$(mktemp)
for threads in 2 1; do
  for round in $(seq "$ROUNDS"); do
    env=(); [ "$threads" = 1 ] && env=(MIDMOE_THREADS=1)
    # Criterion itself runs briefly: the figures used are the bench's own medians.
    out=$(env "${env[@]}" cargo bench -q --bench expert -- --measurement-time 1 --warm-up-time 1 2>&1)
    f32=$(echo "$out" | awk '$1 == "wall" && $2 == "f32" {print $3}')
    int8=$(echo "$out" | awk '$1 == "wall" && $2 == "int8" {print $3}')
    echo "== threads $threads, round $round, load $(cut -d' ' -f1 /proc/loadavg): midmoe median f32 $f32 ms, int8 $int8 ms"
    echo "$out" | grep -E "^(stage|wall)" | sed 's/^/   /'
    "$PY" scripts/bench/ort_stages.py --threads "$threads" --iters 60 2>/dev/null | sed 's/^/   /'
    ort=$("$PY" scripts/bench/ort_resnet18.py --threads "$threads" --iters 150 --midmoe-ms "$f32" 2>/dev/null | tail -4)
    echo "$ort" | sed 's/^/   /'
    ort_ms=$(echo "$ort" | awk '$1 == "onnxruntime" {print $2}')
    echo "$threads $f32 $int8 $ort_ms" >> "$summary"
  done
done
echo
echo "summary: medians over $ROUNDS rounds (ms; ratios are per round, then the median)"
printf '%-8s %10s %10s %10s %12s %13s\n' threads "midmoe f32" "midmoe int8" "ORT fp32" "f32 / ORT" "int8 / ORT"
for threads in 2 1; do
  awk -v t="$threads" '
    function median(a, n,   i, j, x) {
      for (i = 2; i <= n; i++) { x = a[i]; for (j = i - 1; j >= 1 && a[j] > x; j--) a[j + 1] = a[j]; a[j + 1] = x }
      return n % 2 ? a[(n + 1) / 2] : (a[n / 2] + a[n / 2 + 1]) / 2
    }
    $1 == t { n++; f[n] = $2; q[n] = $3; o[n] = $4; rf[n] = $2 / $4; rq[n] = $3 / $4 }
    END { printf "%-8s %10.2f %10.2f %10.2f %12.2f %13.2f\n", t, median(f, n), median(q, n), median(o, n), median(rf, n), median(rq, n) }
  ' "$summary"
done
rm -f "$summary"

#!/usr/bin/env bash
# The one-command GPU check, for whoever has a GPU: no network, a few minutes.
#
#   benches/gpu_check.sh            # RUNS=10 by default; figures land in target/gpu_check/
#
# 1. builds the release binary (offline; MIDMOE_BIN=path uses a prebuilt one instead),
# 2. prints the adapter wgpu picks and whether it is a real GPU (`--backend auto`'s choice),
# 3. on a real GPU: `midmoe bench --backend wgpu --per-kernel` of the paper and compact
#    models, and — when PyTorch sees CUDA — the PyTorch eager reference of the paper model on
#    the same GPU (scripts/bench/torch_policy_gpu.py), then a side-by-side table;
#    without one: says so loudly and runs the tiny model on the adapter there is (lavapipe).
set -euo pipefail
cd "$(dirname "$0")/.."

RUNS=${RUNS:-10}
OUT=${GPU_CHECK_OUT:-target/gpu_check}
# Each step's ceiling, so the whole check stays within ~5 minutes and never hangs.
STEP_TIMEOUT=${STEP_TIMEOUT:-120}
mkdir -p "$OUT"
say() { printf '\n== %s\n' "$*"; }
# Mesa's Vulkan WSI complains on every device open without one (harmless, but noisy).
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then XDG_RUNTIME_DIR=$(mktemp -d); export XDG_RUNTIME_DIR; fi

if [ -n "${MIDMOE_BIN:-}" ]; then
  bin=$MIDMOE_BIN
else
  say "cargo build --release --offline --bin midmoe"
  cargo build --release --offline --bin midmoe
  bin=target/release/midmoe
fi

say "adapter"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
choice=$(timeout "$STEP_TIMEOUT" "$bin" bench --model tiny --backend auto --runs 1 | sed -n 1p) || true
echo "$choice"

if [[ $choice != "backend: wgpu"* ]]; then
  echo
  echo "NO REAL GPU FOUND (${choice#backend: }): the paper/compact GPU figures and the PyTorch"
  echo "comparison need one. Timing the tiny model on the adapter there is instead:"
  if ! timeout "$STEP_TIMEOUT" "$bin" bench --model tiny --backend wgpu --per-kernel --runs 3 \
      --json "$OUT/wgpu_tiny.json"; then
    echo "no wgpu adapter at all (not even lavapipe): nothing to time on wgpu"
  fi
  exit 0
fi

status=0
for model in paper compact; do
  say "midmoe bench --model $model --backend wgpu --per-kernel --runs $RUNS"
  timeout "$STEP_TIMEOUT" "$bin" bench --model "$model" --backend wgpu --per-kernel \
    --runs "$RUNS" --json "$OUT/wgpu_$model.json" || status=1
done

if [ -f "$OUT/wgpu_paper.json" ]; then
  say "paper model, whole inference (4 trunks + 4 experts + encoder + 10 DDIM steps)"
  python3 - "$OUT/wgpu_paper.json" <<'EOF'
import json, sys
m = json.load(open(sys.argv[1]))["modules"].get("policy_inference", {})
if "p50_ms" in m:
    p50 = m["p50_ms"]
    print(f"policy_inference on {m.get('backend')}: p50 {p50:.2f} ms, p99 {m['p99_ms']:.2f} ms"
          f" -> goal <= 20 ms {'MET' if p50 <= 20 else 'NOT met'}")
else:
    print("policy_inference: no figure (see the bench output above for why)")
EOF
fi

torch_json=
if python3 -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
  say "PyTorch eager reference, paper model, same GPU"
  if timeout "$STEP_TIMEOUT" python3 scripts/bench/torch_policy_gpu.py \
      --config models/configs/paper.toml --runs "$RUNS" --json "$OUT/torch_paper.json"; then
    torch_json=$OUT/torch_paper.json
  else
    status=1
  fi
else
  say "PyTorch with CUDA not found: no reference figures (pip install torch to add them)"
fi

if [ -n "$torch_json" ] && [ -f "$OUT/wgpu_paper.json" ]; then
  say "paper model, p50 ms: midmoe wgpu vs PyTorch eager (same GPU)"
  python3 - "$OUT/wgpu_paper.json" "$torch_json" <<'EOF'
import json, sys
ours, ref = (json.load(open(p))["modules"] for p in sys.argv[1:3])
fmt = lambda m, k: f"{m[k]['p50_ms']:.3f}" if k in m and "p50_ms" in m[k] else "-"
print(f"{'module':<18} {'wgpu':>10} {'torch':>10} {'wgpu/torch':>11}")
for k in list(ours) + [k for k in ref if k not in ours]:
    a, b = fmt(ours, k), fmt(ref, k)
    ratio = f"{float(a) / float(b):.2f}" if "-" not in (a, b) and float(b) > 0 else "-"
    print(f"{k:<18} {a:>10} {b:>10} {ratio:>11}")
print("(observation = trunks + experts + encoder + fusion; torch splits trunks and encoder)")
EOF
fi
echo
echo "figures: $OUT/"
exit "$status"

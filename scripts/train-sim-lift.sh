#!/usr/bin/env bash
# Every step that made checkpoints/sim-lift, in order (docs/training.md):
#   scripts/train-sim-lift.sh WORK [PYTHON]
# WORK receives the demonstrations, labels, weights and run directories (≈ 200 MB);
# PYTHON has python/requirements.txt (torch etc.; default /work/venv-torch/bin/python).
# Each step is resumable: rerun the script and finished steps are quick or skipped.
# On a 2-core CPU: demos ≈ 20 min, stage 1 ≈ 15 min, weights ≈ 2 min, each stage 2 ≈ 40 min.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:?usage: scripts/train-sim-lift.sh WORK [PYTHON]}
py=${2:-/work/venv-torch/bin/python}
out=checkpoints/sim-lift
mkdir -p "$work/demos" "$out"
cargo build --release --features hdf5
midmoe=target/release/midmoe
train() { PYTHONPATH=python "$py" -m midmoe_train "$@"; }

# 60 scripted lift demonstrations at the sim config's frame size (seeds 0..59, all succeed).
[ -e "$work/demos/episode_59.hdf5" ] ||
  $midmoe demos --task lift --count 60 --camera-size 96x128 --out "$work/demos"
$midmoe relabel --dataset "$work/demos" --out "$work/labels"

train stage1 --config models/configs/sim.toml --dataset "$work/demos" \
  --labels "$work/labels" --out "$work/runs/stage1" --steps 3000
$midmoe weights --dataset "$work/demos" --model sim \
  --weights "$work/runs/stage1/experts.safetensors" --out "$work/weights"
train stage2 --config models/configs/sim.toml --dataset "$work/demos" \
  --experts "$work/runs/stage1/experts.safetensors" --weights "$work/weights" \
  --out "$work/runs/moe" --steps 6000
train stage2 --config models/configs/sim.toml --dataset "$work/demos" --no-experts \
  --out "$work/runs/no-experts" --steps 6000

# The committed artefacts: checkpoints, logs, curves; then the goldens and the calibration.
for run in stage1 moe no-experts; do
  mkdir -p "$out/$run"
  cp "$work/runs/$run/log.jsonl" "$work/runs/$run/loss.png" "$out/$run/"
done
cp "$work/runs/moe/policy.safetensors" "$out/moe/"
cp "$work/runs/no-experts/policy.safetensors" "$out/no-experts/"
PYTHONPATH=python "$py" scripts/golden/make_checkpoint_goldens.py \
  --checkpoint "$out/moe/policy.safetensors" --dataset "$work/demos"
$midmoe quantize --weights "$out/moe/policy.safetensors" \
  $(printf -- '--calibration %s ' "$out"/moe/calibration/train_*.npy) \
  $(printf -- '--held-out %s ' "$out"/moe/calibration/held_*.npy) \
  --out "$out/moe/policy.calibration.json"

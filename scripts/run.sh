#!/usr/bin/env bash
# The main job on a fresh machine: the world's pinned Python once (scripts/world-venv.sh;
# nothing to do when it is there), then `midmoe run` — lift in the simulated world, in
# lockstep, with the committed trained checkpoint; it ends with the episode's verdict.
# Arguments go to `midmoe run` (`--sim-bus`: the system on the simulated servo bus instead).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/world-venv.sh
exec cargo run --release -- run "$@"

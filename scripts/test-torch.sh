#!/usr/bin/env bash
# The Python suites that need torch: the PyTorch reference's self-checks, the peer's split of
# the model, and the trainer (with its smoke test: a few steps of both stages on a tiny
# dataset, the loss falls, and `midmoe forward` runs the export as PyTorch does).
# scripts/test.sh runs this after the cargo tests; run it alone after any change to python/.
#
# Installs python/requirements.txt (pinned) into target/torch-venv when the venv is missing
# or the file changed: torch from PyPI is the CUDA build, ~5.7 GB, ~2.5 min on CI's machine.
# The `midmoe` binary is $MIDMOE_BIN, else the one the workspace's test build makes.
#
#   scripts/test-torch.sh          run the suites
#   scripts/test-torch.sh --list   print them (scripts/test.sh runs every other python/*/test_*.py
#                                  without torch)
set -euo pipefail
cd "$(dirname "$0")/.."

suites=(python/midmoe_ref/test_ref.py python/midmoe_peer/test_peer_torch.py python/midmoe_train/test_train.py)
if [ "${1:-}" = --list ]; then
  printf '%s\n' "${suites[@]}"
  exit 0
fi
if (($#)); then
  echo "usage: scripts/test-torch.sh [--list]" >&2
  exit 2
fi

venv=target/torch-venv
req=python/requirements.txt
want=$(sha256sum "$req" | cut -d' ' -f1)
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$venv/.requirements.sha256" 2>/dev/null)" != "$want" ]; then
  echo "installing $req into $venv (torch from PyPI: ~5.7 GB)"
  start=$SECONDS
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check -r "$req"
  echo "$want" >"$venv/.requirements.sha256"
  echo "installed in $((SECONDS - start)) s"
fi
"$venv/bin/python" -c 'import torch, torchvision, diffusers, safetensors, h5py, pytest; print("torch", torch.__version__, "pytest", pytest.__version__)'

if [ -z "${MIDMOE_BIN:-}" ]; then
  # The same build as scripts/test.sh's tests (and its flags), so nothing is built twice.
  export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
  export CARGO_PROFILE_DEV_DEBUG="${CARGO_PROFILE_DEV_DEBUG:-line-tables-only}"
  export CARGO_PROFILE_RELEASE_DEBUG="${CARGO_PROFILE_RELEASE_DEBUG:-0}"
  cargo test -q --workspace --all-features --no-run
  MIDMOE_BIN="$PWD/${CARGO_TARGET_DIR:-target}/debug/midmoe"
fi
[ -x "$MIDMOE_BIN" ] || { echo "MIDMOE_BIN=$MIDMOE_BIN is not an executable" >&2; exit 1; }
export MIDMOE_BIN

rc=0
PYTHONPATH="$PWD/python" "$venv/bin/python" -m pytest -p no:cacheprovider -q "${suites[@]}" || rc=$?
# pytest's 5: nothing collected. Never a pass: these suites hold tests.
[ "$rc" != 5 ] || echo "pytest collected no tests from ${suites[*]}" >&2
exit "$rc"

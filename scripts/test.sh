#!/usr/bin/env bash
# The whole test suite, on a fresh Debian machine: installs what it needs, then checks
# formatting, lints, the no_std build, and runs every test (unit, property,
# hardware-in-the-loop against the simulated servo bus, and the official DynamixelSDK).
set -euo pipefail
cd "$(dirname "$0")/.."

say() { printf '\n== %s\n' "$*"; }

# System packages: python3-venv for the DynamixelSDK peer; libhdf5-dev (found through
# pkg-config) for episode replay, the runtime's `hdf5` feature that --all-features turns on.
# Installed only when missing, so a developer machine is not touched needlessly.
need_pkgs=()
python3 -c 'import venv, ensurepip' 2>/dev/null || need_pkgs+=(python3-venv)
command -v pkg-config >/dev/null || need_pkgs+=(pkg-config)
pkg-config --exists hdf5 2>/dev/null || [ -e /usr/include/hdf5/serial/hdf5.h ] || need_pkgs+=(libhdf5-dev)
# The WGSL kernels' device tests run on Mesa lavapipe (Vulkan on the CPU) when no GPU exists.
ldconfig -p 2>/dev/null | grep -q 'libvulkan\.so\.1' || need_pkgs+=(libvulkan1)
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || need_pkgs+=(mesa-vulkan-drivers)
if ((${#need_pkgs[@]})); then
  say "installing system packages: ${need_pkgs[*]}"
  if [ "$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_pkgs[@]}"
fi

# The official ROBOTIS DynamixelSDK (PyPI), used as a peer against the simulator. If it
# cannot be installed the SDK test says so loudly and is skipped; it never passes silently.
venv=target/sdk-venv
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import dynamixel_sdk' 2>/dev/null; then
  say "installing dynamixel-sdk into $venv"
  python3 -m venv "$venv" && "$venv/bin/pip" install -q 'dynamixel-sdk==4.1.0' pyserial || true
fi
if "$venv/bin/python" -c 'import dynamixel_sdk' 2>/dev/null; then
  export MIDMOE_SDK_PYTHON="$PWD/$venv/bin/python"
  export MIDMOE_REQUIRE_SDK=1
else
  echo "WARNING: dynamixel-sdk could not be installed; the SDK interoperability test will be SKIPPED" >&2
fi

# The simulated world (MuJoCo + gym-aloha, pinned, in target/world-venv). Its tests are
# required from here on: an install that failed fails them loudly instead of skipping.
say "the world's Python (scripts/world-venv.sh)"
scripts/world-venv.sh || echo "WARNING: the world's Python could not be installed; the world tests will FAIL" >&2
export MIDMOE_WORLD_PYTHON="$PWD/target/world-venv/bin/python"
export MIDMOE_REQUIRE_WORLD=1

# A Vulkan adapter exists here (lavapipe at least): a missing one must fail the GPU tests,
# not skip them.
export MIDMOE_REQUIRE_GPU=1
# Mesa's Vulkan WSI complains on every device open without one (harmless, but noisy).
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then XDG_RUNTIME_DIR=$(mktemp -d); export XDG_RUNTIME_DIR; fi

# Disk: a clean build of the whole workspace (wgpu, naga, criterion, three profiles) is
# many GB, and CI machines share their disk. Full debug info and incremental caches are
# most of that and buy nothing in a one-shot run; line tables keep backtraces useful.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
export CARGO_PROFILE_DEV_DEBUG="${CARGO_PROFILE_DEV_DEBUG:-line-tables-only}"
export CARGO_PROFILE_RELEASE_DEBUG="${CARGO_PROFILE_RELEASE_DEBUG:-0}"

say "cargo fmt --check"
cargo fmt --all -- --check

say "cargo clippy -D warnings"
cargo clippy --workspace --all-targets --all-features -- -D warnings

say "no_std build of the firmware_bridge core"
cargo build -p firmware_bridge --no-default-features

say "the world takes models without the GPU backend"
world_tree=$(cargo tree -p midmoe-world -e normal --all-features)
if grep -q wgpu <<<"$world_tree"; then
  echo "midmoe-world reaches wgpu: a dependency asks for models' or kernels' gpu" >&2
  exit 1
fi

say "tests"
cargo test --workspace --all-features

# The Python suites (pytest, docs/testing.md). Those that need no torch run in the world's
# venv (numpy, pytest); scripts/test-torch.sh lists those that do and runs them in its own
# venv (torch's install adds ~2.5 min to a clean run), its smoke test on the binary just built.
say "python tests without torch (pytest in target/world-venv)"
mapfile -t torch_suites < <(scripts/test-torch.sh --list)
no_torch=()
for f in python/*/test_*.py; do
  [[ " ${torch_suites[*]} " == *" $f "* ]] || no_torch+=("$f")
done
((${#no_torch[@]})) || { echo "no torch-free Python suites found under python/" >&2; exit 1; }
"$MIDMOE_WORLD_PYTHON" -c 'import pytest' || { echo "pytest missing from target/world-venv (scripts/world-venv.sh installs it)" >&2; exit 1; }
rc=0
# MIDMOE_BIN: the peer's tests compare their reading of the rig with `midmoe rig`'s.
MIDMOE_BIN="$PWD/${CARGO_TARGET_DIR:-target}/debug/midmoe" \
  PYTHONPATH="$PWD/python" "$MIDMOE_WORLD_PYTHON" -m pytest -p no:cacheprovider -q "${no_torch[@]}" || rc=$?
# pytest's 5: nothing collected. Never a pass: these suites hold tests.
[ "$rc" != 5 ] || echo "pytest collected no tests from ${no_torch[*]}" >&2
((rc == 0)) || exit "$rc"

say "python tests with torch (scripts/test-torch.sh)"
MIDMOE_BIN="$PWD/${CARGO_TARGET_DIR:-target}/debug/midmoe" scripts/test-torch.sh

# Every kernel family on the lower ISA tiers the CI machine has (the unit tests compare the
# kernels themselves tier by tier): the policy, the ResNets and int8 against their goldens
# with AVX2 only, and on the portable path an aarch64 build would run.
for tier in avx2 portable; do
  say "the $tier tier through the policy (MIDMOE_ISA=$tier)"
  MIDMOE_ISA=$tier cargo test -q --workspace --all-features --test policy_parity --test resnet_parity --test int8_accuracy
done

# The triple buffer's interleavings, model-checked by loom (runtime/sync/tests/loom_triple_buffer.rs).
# Exhaustive (no LOOM_MAX_PREEMPTIONS bound): ~34k executions, seconds in release; its own
# target dir because --cfg loom rebuilds everything. Export LOOM_MAX_PREEMPTIONS=3 to bound it.
say "loom model checks (midmoe-sync)"
RUSTFLAGS="--cfg loom" CARGO_TARGET_DIR=target/loom \
  cargo test -p midmoe-sync --release --test loom_triple_buffer

# Every bench, each benchmark run once (criterion's test mode: `cargo test` does not pass
# `--bench`; benches/policy.rs, which has its own main, follows the same convention), so a
# bench that panics fails here. Built with the test build's dependencies (dev profile,
# already compiled above) rather than a second optimised build of everything: nothing is
# measured; `cargo bench` measures with the bench profile. Only bench targets run: the
# libs and bins say `bench = false`.
say "benches, each once (cargo test --benches)"
cargo test --workspace --all-features --benches

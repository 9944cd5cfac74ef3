#!/usr/bin/env bash
# The simulated world's Python (MuJoCo, gym-aloha's scenes and rewards, dm-control which
# gym_aloha's tasks import) in target/world-venv, pinned to the versions the world was
# built and checked against, plus the EGL/Mesa libraries MuJoCo renders with headless,
# and pytest, which runs the Python suites that need no torch (scripts/test.sh).
# Idempotent: does nothing when the venv already imports everything.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/world-venv
pins=(mujoco==3.8.1 gym-aloha==0.1.5 dm-control==1.0.41 numpy==2.4.6 pytest==9.2.0)

need_pkgs=()
for pkg in libegl1 libgl1-mesa-dri; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_pkgs+=("$pkg")
done
python3 -c 'import venv, ensurepip' 2>/dev/null || need_pkgs+=(python3-venv)
if ((${#need_pkgs[@]})); then
  echo "installing system packages for the world: ${need_pkgs[*]}"
  if [ "$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_pkgs[@]}"
fi

if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c 'import mujoco, gym_aloha, dm_control, pytest' 2>/dev/null; then
  exit 0
fi
echo "installing the world's Python packages into $venv: ${pins[*]}"
python3 -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check "${pins[@]}"
"$venv/bin/python" -c 'import mujoco, gym_aloha, dm_control, pytest; print("world venv: mujoco", mujoco.__version__, "pytest", pytest.__version__)'

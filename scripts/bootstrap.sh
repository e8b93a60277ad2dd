#!/usr/bin/env bash
# Sets up everything mani_skill_cataract needs on a fresh Debian 12/13 (or Ubuntu) machine, then runs a job:
#   bash scripts/bootstrap.sh demo [args]   render an episode of the scripted keratome approach (video + PNGs)
#   bash scripts/bootstrap.sh test [args]   run the test suite (pytest args pass through)
#   bash scripts/bootstrap.sh setup         only set up
# Idempotent: a second run only checks what is there. MSC_VENV chooses the virtual environment (default .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${MSC_VENV:-$PWD/.venv}
SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo

have_nvidia() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; }

lavapipe_ok() {
  # SAPIEN needs lavapipe from Mesa >= 24.3 when it renders without a GPU.
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null) || return 1
  dpkg --compare-versions "$v" ge 24.3 || return 1
  dpkg-query -W libvulkan1 >/dev/null 2>&1
}

install_system_packages() {
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: no apt-get here; install Mesa >= 24.3 lavapipe (mesa-vulkan-drivers) and libvulkan1 yourself" >&2
    return
  fi
  lavapipe_ok && return
  export DEBIAN_FRONTEND=noninteractive
  local codename
  codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
  if [ "$codename" = bookworm ]; then
    # Debian 12's own Mesa (22.3) lavapipe lacks an extension SAPIEN needs; bookworm-backports carries 25.x.
    if ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
    fi
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  lavapipe_ok || have_nvidia || echo "bootstrap: warning: no lavapipe >= Mesa 24.3; software rendering will fail" >&2
}

install_python_packages() {
  [ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
  local py="$VENV/bin/python"
  if ! "$py" -c "import torch" 2>/dev/null; then
    if have_nvidia; then
      "$py" -m pip install -q torch
    else
      # Prefer the CPU build where the index has it: the default build carries several GB of CUDA libraries.
      "$py" -m pip install -q torch==2.13.0 || "$py" -m pip install -q torch
    fi
  fi
  "$py" -m pip install -q -e ".[dev]"
}

install_system_packages
install_python_packages
PY="$VENV/bin/python"
job=${1:-demo}
[ $# -gt 0 ] && shift
case "$job" in
  demo) exec "$PY" -m mani_skill_cataract.examples.render_episode "$@" ;;
  test) exec "$PY" -m pytest -q "$@" ;;
  setup) echo "bootstrap: ready ($VENV)" ;;
  *) echo "bootstrap: unknown job '$job'; accepted: demo, test, setup" >&2; exit 2 ;;
esac

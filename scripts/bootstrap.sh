#!/usr/bin/env bash
# Sets up everything mani_skill_cataract needs on a fresh Debian 12/13 (or Ubuntu) machine, then runs a job:
#   bash scripts/bootstrap.sh demo [args]   render an episode of the scripted keratome approach (video + PNGs)
#   bash scripts/bootstrap.sh test [args]   lint (ruff), then run the test suite (pytest args pass through)
#   bash scripts/bootstrap.sh setup         only set up
# Idempotent: a second run only checks what is there. MSC_VENV chooses the virtual environment (default .venv);
# TORCH_INDEX_URL, if set, is the index torch is installed from (say PyTorch's CPU-only index on a laptop).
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

python_ok() { python3 -c "import venv, ensurepip" >/dev/null 2>&1; }

apt_get() { $SUDO env DEBIAN_FRONTEND=noninteractive apt-get "$@"; }

install_system_packages() {
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: no apt-get here; install python3 with venv, and Mesa >= 24.3 lavapipe (mesa-vulkan-drivers) with libvulkan1, yourself" >&2
    return
  fi
  if lavapipe_ok && python_ok; then return; fi
  if [ -n "$SUDO" ] && ! command -v sudo >/dev/null 2>&1; then
    echo "bootstrap: system packages are missing and this user cannot install them (no sudo): python3-venv, mesa-vulkan-drivers (>= 24.3), libvulkan1" >&2
    exit 1
  fi
  local codename
  codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
  apt_get update -qq
  apt_get install -y -qq python3 python3-venv ca-certificates >/dev/null
  if [ "$codename" = bookworm ]; then
    # Debian 12's own Mesa (22.3) lavapipe lacks an extension SAPIEN needs; bookworm-backports carries 25.x.
    if ! grep -qsE '^[^#]*bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources; then
      local mirror  # the machine's own Debian mirror, the one apt serves bookworm/main from
      mirror=$(apt-cache policy | awk '$3 == "bookworm/main" {print $2; exit}')
      echo "deb $mirror bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
      apt_get update -qq
    fi
    apt_get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    apt_get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  lavapipe_ok || have_nvidia || echo "bootstrap: warning: no lavapipe >= Mesa 24.3; software rendering will fail" >&2
}

install_python_packages() {
  # A venv left broken by an earlier failed run (no pip) is made again.
  "$VENV/bin/python" -m pip --version >/dev/null 2>&1 || { rm -rf "$VENV"; python3 -m venv "$VENV"; }
  local py="$VENV/bin/python"
  if ! "$py" -c "import torch" 2>/dev/null; then
    if [ -n "${TORCH_INDEX_URL:-}" ]; then
      "$py" -m pip install -q torch --index-url "$TORCH_INDEX_URL"  # e.g. PyTorch's CPU-only wheel index
    elif have_nvidia; then
      "$py" -m pip install -q torch
    else
      # 2.13.0 has a CPU build in this project's machines' wheelhouse; elsewhere pip takes the default build.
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
  test)
    # Lint and format first (configured in pyproject.toml), then the tests.
    "$VENV/bin/ruff" check . && "$VENV/bin/ruff" format --check . >/dev/null || {
      echo "bootstrap: ruff found lint or formatting to fix (ruff check --fix . && ruff format .)" >&2; exit 1; }
    exec "$PY" -m pytest -q "$@" ;;
  setup) echo "bootstrap: ready ($VENV)" ;;
  *) echo "bootstrap: unknown job '$job'; accepted: demo, test, setup" >&2; exit 2 ;;
esac

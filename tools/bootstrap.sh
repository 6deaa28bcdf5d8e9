#!/usr/bin/env bash
# One-time, idempotent set-up of the checkout's .venv (and, as root on Debian, the few system
# libraries it needs). Fast when already done: a stamp keyed on pyproject.toml skips pip.
#   tools/bootstrap.sh          runtime only (for `make serve`)
#   tools/bootstrap.sh dev      runtime + dev extras + Chromium for browser tests (`make test`)
set -euo pipefail
cd "$(dirname "$0")/.."
MODE="${1:-run}"
PY="${PYTHON:-python3}"
VENV=.venv

apt_install() {
  # Install Debian packages when we are root and they are missing; otherwise say what is needed.
  local missing=()
  for pkg in "$@"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
  [ ${#missing[@]} -eq 0 ] && return 0
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "bootstrap: apt-get install ${missing[*]}"
    apt-get update -qq >/dev/null || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "bootstrap: please install these Debian packages: ${missing[*]}" >&2
  fi
}

# open3d's wheel links libusb and libgomp.
if command -v dpkg-query >/dev/null; then
  apt_install libusb-1.0-0 libgomp1
  if [ "$MODE" = dev ] && [ ! -x /usr/bin/chromium ]; then
    apt_install chromium
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "bootstrap: creating $VENV with $($PY --version)"
  "$PY" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"

# Torch first, and a CPU build: an unpinned torch from PyPI is a multi-GB CUDA build.
#   TORCH_VERSION    the version to install (default 2.13.0; any release grim supports works)
#   TORCH_INDEX_URL  where to get it; unset: a wheel of that version in pip's find-links folder
#                    if there is one (these machines), else PyTorch's CPU index. For a GPU build
#                    set it to a CUDA index, e.g. https://download.pytorch.org/whl/cu128, or ""
#                    for whatever pip's own configuration resolves.
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
if [ -z "${TORCH_INDEX_URL+set}" ]; then
  TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
  for dir in ${PIP_FIND_LINKS:-} $("$VENV/bin/python" -m pip config get global.find-links 2>/dev/null || true); do
    if compgen -G "$dir/torch-${TORCH_VERSION}[+-]*.whl" >/dev/null; then TORCH_INDEX_URL=""; fi
  done
fi
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  echo "bootstrap: installing torch==$TORCH_VERSION${TORCH_INDEX_URL:+ from $TORCH_INDEX_URL}"
  $PIP install -q --disable-pip-version-check ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "torch==$TORCH_VERSION"
fi

extras="examples"
[ "$MODE" = dev ] && extras="dev,examples"
key=$( (cat pyproject.toml; echo "$extras") | sha256sum | cut -c1-16)
stamp="$VENV/.grim-installed-$key"
if [ ! -f "$stamp" ]; then
  echo "bootstrap: installing grim-studio[$extras] (editable)"
  $PIP install -q --disable-pip-version-check -e ".[$extras]"
  rm -f "$VENV"/.grim-installed-*
  touch "$stamp"
fi

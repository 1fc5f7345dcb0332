#!/usr/bin/env bash
# Create (or reuse) .venv inside the checkout and install img-capture into it.
#   IMG_TORCH=cpu   (default) install the CPU build of torch first when none is present
#   IMG_TORCH=keep  install whatever torch pip picks for the range in pyproject.toml (CUDA on Linux)
#   IMG_TORCH='torch==X.Y.Z --index-url ...'  any pip requirement/arguments for torch
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${IMG_VENV:-.venv}
PY=${PYTHON:-python3}

have_libusb() { "$PY" - <<'PY'
import ctypes.util, sys
sys.exit(0 if ctypes.util.find_library("usb-1.0") else 1)
PY
}
if [ "$(uname -s)" = Linux ] && ! have_libusb; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0-0 (needed by open3d)" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q libusb-1.0-0 >/dev/null \
      || { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "setup: error: open3d needs the system library libusb-1.0; install it with: sudo apt-get install libusb-1.0-0" >&2
    exit 1
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV" || { echo "setup: error: '$PY -m venv' failed; install python3-venv" >&2; exit 1; }
fi
VPY="$VENV/bin/python"
stamp="$VENV/.img-capture-installed"
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ]; then
  exit 0
fi
"$VPY" -m pip install -q --upgrade pip >/dev/null
TORCH_CHOICE=${IMG_TORCH:-cpu}
if ! "$VPY" -c "import torch" 2>/dev/null; then
  case "$TORCH_CHOICE" in
    cpu)  "$VPY" -m pip install -q "torch==2.13.0" || "$VPY" -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu ;;
    keep) ;;
    *)    # shellcheck disable=SC2086
          "$VPY" -m pip install -q $TORCH_CHOICE ;;
  esac
fi
"$VPY" -m pip install -q -e ".[test]"
touch "$stamp"

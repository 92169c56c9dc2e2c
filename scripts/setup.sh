#!/usr/bin/env bash
# Installs what the project needs, idempotently: system GL libraries (apt, when root), a virtual
# environment in .venv with the CPU build of torch where there is no NVIDIA GPU, and the package itself.
# Usage: scripts/setup.sh [dev|plots|dask|physics ...]   (extras to install; default: dev,plots,dask,physics)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
EXTRAS=${1:-dev,plots,dask,physics}

have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
missing=()
have_lib 'libEGL.so.1' || missing+=(libegl1)
have_lib 'libGL.so.1' || missing+=(libgl1)
have_lib 'libOSMesa.so' || missing+=(libosmesa6)
[ -e /usr/share/glvnd/egl_vendor.d/50_mesa.json ] || missing+=(libegl-mesa0)
ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1 || missing+=(libgl1-mesa-dri)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing system packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: missing system packages; run: sudo apt-get install -y ${missing[*]}" >&2
    exit 1
  fi
fi

if ! "$PY" -c 'import sys; assert sys.version_info >= (3, 10)' 2>/dev/null; then
  echo "setup: Python >= 3.10 is needed; found: $("$PY" --version 2>&1)" >&2; exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV" || { echo "setup: cannot create a venv; run: sudo apt-get install -y python3-venv" >&2; exit 1; }
fi
PIP="$VENV/bin/python -m pip"
# the versions pip cannot resolve on its own, declared in pyproject.toml ([tool.innovcnn.setup])
setup_pin() { sed -n "/^\[tool.innovcnn.setup\]/,/^\[/s/^$1 = \"\(.*\)\"/\1/p" pyproject.toml; }
TORCH=$(setup_pin torch); PYOPENGL=$(setup_pin pyopengl)
[ -n "$TORCH" ] && [ -n "$PYOPENGL" ] || { echo "setup: pyproject.toml lacks [tool.innovcnn.setup] torch / pyopengl" >&2; exit 1; }
if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
  if command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; then
    echo "setup: NVIDIA GPU found: installing the default (CUDA) torch build"
    $PIP install -q "$TORCH"
  else
    echo "setup: no GPU: installing the CPU build of torch"
    $PIP install -q --retries 0 --timeout 10 --index-url https://download.pytorch.org/whl/cpu "$TORCH" 2>/dev/null \
      || $PIP install -q "$TORCH"
  fi
fi
stamp="$VENV/.installed-$(cat pyproject.toml | sha1sum | cut -c1-12)-$EXTRAS"
if [ ! -e "$stamp" ]; then
  $PIP install -q -e ".[${EXTRAS}]"
  # pyrender pins PyOpenGL 3.1.0, which cannot load OSMesa; >= 3.1.4 works for EGL and OSMesa alike.
  $PIP install -q "$PYOPENGL" 2>&1 | { grep -v -e "dependency resolver" -e "requires PyOpenGL==3.1.0" || true; }
  touch "$stamp"
fi
echo "setup: ready ($VENV)"

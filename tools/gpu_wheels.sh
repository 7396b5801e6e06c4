#!/usr/bin/env bash
# Download (here, with PyPI reachable) the wheels tools/gpu_check.sh needs on a device machine that has
# torch, numpy, scipy, pytest and hypothesis but no piqp/clarabel/highspy (Python 3.12, x86-64).
# Usage: tools/gpu_wheels.sh [DIR]   (default .whl, which .git/info/exclude should ignore)
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${1:-.whl}
mkdir -p "$DIR"
PY=${PYTHON:-.venv/bin/python}
plat=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_24_x86_64 manylinux_2_17_x86_64 \
         manylinux2014_x86_64 manylinux1_x86_64; do plat+=(--platform "$p"); done
for pkg in piqp clarabel highspy; do
  ver=$("$PY" -c "import importlib.metadata as m; print(m.version('$pkg'))")
  "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    "${plat[@]}" -d "$DIR" "$pkg==$ver"
done
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
ls -la "$DIR"

#!/usr/bin/env bash
# One call on a CUDA machine: check and time the proposed planner's CUDA path.
#   1. installs the carried wheels (.whl/, from tools/gpu_wheels.sh) into /tmp/site when present;
#   2. runs the CUDA tests (pytest -m gpu: Lemke batch == per-problem, float32/float64, CPU == CUDA, the
#      ADMM on CUDA) of the core test files;
#   3. times the dual update (tools/bench_dual_update.py) and the MPC step (tools/bench_mpc.py) on CPU and
#      CUDA in the same run, so the ratios are from one machine.
# Results: tools/results/cuda/*cuda*.json|md (and $OUT/ when set, for the device tool to bring back).
# Usage (device tool):  run command="bash tools/gpu_check.sh" carry=[".whl"] timeout_s=540
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
PY=${PYTHON:-python3}
if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl \
    || { echo "gpu_check: wheel install failed"; exit 2; }
  export PYTHONPATH=/tmp/site:${PYTHONPATH:-}
fi
export PYTHONPATH=$PWD:${PYTHONPATH:-}
RES=tools/results/cuda
mkdir -p "$RES"
"$PY" - <<'PYEOF' || { echo "gpu_check: no CUDA device or a missing package (see above)"; exit 2; }
import importlib, sys
missing = [m for m in ("torch", "numpy", "scipy", "piqp", "pytest", "hypothesis") if importlib.util.find_spec(m) is None]
if missing:
    sys.exit(f"missing packages: {missing} (carry wheels: tools/gpu_wheels.sh)")
import torch
if not torch.cuda.is_available():
    sys.exit("torch.cuda.is_available() is False")
print("device:", torch.cuda.get_device_name(0), "torch", torch.__version__)
PYEOF
rc=0
timeout 240 "$PY" -m pytest -q -m gpu -p no:cacheprovider --junitxml="$RES/gpu_tests_cuda.xml" \
  tests/test_lcp.py tests/test_dual_qp.py tests/test_models.py tests/test_scale_admm.py \
  tests/test_moving_obstacles.py 2>&1 | tee "$RES/gpu_tests_cuda.log" || rc=1
timeout 150 "$PY" tools/bench_dual_update.py --quick --out "$RES" 2>&1 | tail -20 || rc=1
timeout 150 "$PY" tools/bench_mpc.py --quick --device all --out "$RES" 2>&1 | tail -20 || rc=1
for f in "$RES"/bench_dual_update*.json "$RES"/bench_dual_update*.md "$RES"/bench_mpc*.json "$RES"/bench_mpc*.md; do
  [ -f "$f" ] || continue
  b=$(basename "$f"); mv "$f" "$RES/${b%.*}_cuda.${b##*.}"
done
if [ -n "${OUT:-}" ]; then cp "$RES"/* "$OUT"/ 2>/dev/null; fi
ls -la "$RES"
exit $rc

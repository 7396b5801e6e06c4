#!/usr/bin/env bash
# The recorder against rerun-sdk 0.39 (the newest release for JetPack 6's Python 3.10): a small venv with only
# rerun-sdk 0.39 in it, layered over the project's .venv (a .pth file adds .venv's site-packages and the repo after
# its own, so rerun 0.39 shadows .venv's newer one), then the recorder tests, which write real .rrd files and
# read them back with rerun's own reader.
# Usage: tools/check_rerun039.sh [VENV]   (default .venv; the overlay lives in VENV-rerun039)
set -euo pipefail
cd "$(dirname "$0")/.."
BASE=${1:-.venv}
OVER="$BASE-rerun039"
if [[ ! -x "$OVER/bin/python" ]] || ! "$OVER/bin/python" -c 'import rerun, sys; sys.exit(rerun.__version__[:4] != "0.39")' 2>/dev/null; then
    rm -rf "$OVER"
    python3 -m venv "$OVER"
    "$OVER/bin/python" -m pip install -q "rerun-sdk==0.39.*"
fi
SITE_BASE=$("$BASE/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
SITE_OVER=$("$OVER/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
printf '%s\n%s\n' "$SITE_BASE" "$PWD" > "$SITE_OVER/zz_flightstack_base.pth"
"$OVER/bin/python" -c 'import rerun; assert rerun.__version__.startswith("0.39"), rerun.__version__; print("rerun-sdk", rerun.__version__)'
"$OVER/bin/python" -m pytest -q -p no:cacheprovider tests/test_record_recorder.py tests/test_record_meshes.py

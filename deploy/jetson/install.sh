#!/usr/bin/env bash
# Install flightstack on a Jetson (JetPack 6, Ubuntu 22.04, Python 3.10) as a systemd service.
#
#   sudo deploy/jetson/install.sh [--torch-wheel PATH_OR_URL] [--prefix /opt/flightstack] [--no-enable]
#
# What it does (idempotent; safe to re-run after a `git pull`):
#   1. creates the system user `flightstack` (groups dialout for the UART),
#   2. creates a venv in PREFIX/venv with --system-site-packages off, installs NVIDIA's JetPack torch
#      wheel (PyPI's aarch64 torch has no CUDA for Jetson), then this repository (`pip install .`)
#      with rerun-sdk<=0.39 (the last release supporting Python 3.10),
#   3. installs /etc/flightstack/flightstack.toml (only if absent; yours is never overwritten) and
#      the unit /etc/systemd/system/flightstack.service, then `systemctl daemon-reload`,
#   4. enables the service (not started: start it once the config and mission are in place),
#   5. runs `flightstack doctor` (torch/CUDA, config) and prints its verdict.
set -euo pipefail

PREFIX=/opt/flightstack
TORCH_WHEEL=""
ENABLE=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --prefix) PREFIX="$2"; shift 2 ;;
        --torch-wheel) TORCH_WHEEL="$2"; shift 2 ;;
        --no-enable) ENABLE=0; shift ;;
        -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
done

if [[ $EUID -ne 0 ]]; then
    echo "install.sh: run as root (sudo): it creates a user, $PREFIX and a systemd unit" >&2
    exit 1
fi
REPO="$(cd "$(dirname "$0")/../.." && pwd)"
PY=python3
PYVER="$($PY -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
echo "== flightstack install: repo $REPO -> $PREFIX (python $PYVER)"

id -u flightstack >/dev/null 2>&1 || useradd --system --home-dir /var/lib/flightstack --create-home \
    --shell /usr/sbin/nologin --groups dialout flightstack
install -d -o root -g root "$PREFIX"
install -d -o flightstack -g flightstack /var/lib/flightstack
install -d -o root -g flightstack -m 0750 /etc/flightstack

"$PY" -m venv "$PREFIX/venv"
PIP="$PREFIX/venv/bin/pip"
"$PIP" install -q --upgrade pip
if [[ -n "$TORCH_WHEEL" ]]; then
    "$PIP" install "$TORCH_WHEEL"
elif ! "$PREFIX/venv/bin/python" -c 'import torch' 2>/dev/null; then
    echo "install.sh: no torch yet. Pass --torch-wheel with NVIDIA's JetPack 6 wheel, e.g." >&2
    echo "  https://developer.download.nvidia.com/compute/redist/jp/v61/pytorch/ (see README.md)" >&2
    exit 1
fi
EXTRA=()
if [[ "$PYVER" == "3.10" ]]; then
    EXTRA=("rerun-sdk<=0.39" "tomli>=2.0")
fi
"$PIP" install -q "$REPO" "${EXTRA[@]}"
cp -r "$REPO/deploy" "$PREFIX/"

if [[ ! -e /etc/flightstack/flightstack.toml ]]; then
    install -o root -g flightstack -m 0640 "$REPO/deploy/jetson/flightstack.toml" /etc/flightstack/flightstack.toml
    echo "== installed the default config /etc/flightstack/flightstack.toml (edit link.url, mission.file)"
else
    echo "== kept the existing /etc/flightstack/flightstack.toml"
fi
sed "s#/opt/flightstack#$PREFIX#g" "$REPO/deploy/jetson/flightstack.service" > /etc/systemd/system/flightstack.service
install -d /etc/systemd/system/flightstack.service.d
systemctl daemon-reload
if [[ $ENABLE -eq 1 ]]; then
    systemctl enable flightstack.service
fi
echo "== building the compiled CPU Lemke kernel for the service user (gcc, about 2 s; cached in its home):"
install -d -o flightstack -g flightstack -m 0755 /var/lib/flightstack
sudo -u flightstack env HOME=/var/lib/flightstack "$PREFIX/venv/bin/python" -c \
    "from flightstack.solvers.lcp import lemke_kernel_available as k; print('kernel ok' if k() else 'no kernel: torch path')" \
    || echo "   (failed: the planner falls back to the batched torch Lemke path)"
echo "== doctor (config + torch/CUDA; the link check needs the autopilot connected):"
"$PREFIX/venv/bin/flightstack" doctor --config /etc/flightstack/flightstack.toml --skip-link --skip-zenoh || true
echo "== done. Start with: sudo systemctl start flightstack; logs: journalctl -u flightstack -f"

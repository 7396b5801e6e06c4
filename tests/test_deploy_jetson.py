"""deploy/jetson: the systemd unit verifies, the drop-in too, install.sh parses, the notes cover the essentials."""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from flightstack.onboard.config import deployed_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "jetson"
UNIT = DEPLOY / "flightstack.service"
DROPIN = DEPLOY / "flightstack.service.d" / "10-realtime.conf.example"


def _unit_sections(text: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read_string(text)
    return cp


def test_unit_is_type_notify_with_watchdog_and_clean_stop():
    cp = _unit_sections(UNIT.read_text())
    svc = cp["Service"]
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
    assert svc["WatchdogSec"].endswith("s") and float(svc["WatchdogSec"][:-1]) >= 1.0
    assert svc["KillSignal"] == "SIGTERM" and svc["Restart"] == "on-failure"
    assert "flightstack run --config /etc/flightstack/flightstack.toml" in svc["ExecStart"]
    # the stop timeout covers the longest clean stop with the deployed config: braking on the planner, the SIGTERM
    # hold, moving to a clear landing spot, the hold there and the landing
    c = deployed_config()
    longest = (c.failsafe.brake_timeout_s + c.failsafe.sigterm_hold_s + c.mission.land_relocate_timeout_s
               + c.mission.land_hold_s + c.mission.land_timeout_s)
    assert float(svc["TimeoutStopSec"][:-1]) > longest, longest
    assert cp["Install"]["WantedBy"] == "multi-user.target"


def _verify(tmp_path: Path, text: str, name: str) -> subprocess.CompletedProcess:
    # verify checks that ExecStart exists: point it at a real executable in a copy
    exe = shutil.which("true") or "/bin/true"
    unit = tmp_path / name
    unit.write_text(text.replace("/opt/flightstack/venv/bin/flightstack", exe))
    return subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not available")
def test_systemd_analyze_verify_unit_and_dropin(tmp_path):
    r = _verify(tmp_path, UNIT.read_text(), "flightstack.service")
    if "Failed to" in r.stderr and "bus" in r.stderr.lower() and r.returncode != 0:
        pytest.skip(f"systemd-analyze cannot run here: {r.stderr.strip()[:200]}")
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip() == "", r.stderr  # warnings ("Unknown key ... ignoring") count as failures
    # the drop-in's [Service] keys, as systemd would merge them
    r2 = _verify(tmp_path, UNIT.read_text() + "\n" + DROPIN.read_text(), "flightstack-dropin.service")
    assert r2.returncode == 0 and r2.stderr.strip() == "", r2.stderr
    # and verify does catch a broken unit (the check is not vacuous)
    r3 = _verify(tmp_path, UNIT.read_text().replace("Type=notify", "Type=notifyy"), "broken.service")
    assert "notifyy" in r3.stderr


def test_install_script_parses_and_has_the_steps():
    assert shutil.which("bash")
    r = subprocess.run(["bash", "-n", str(DEPLOY / "install.sh")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    text = (DEPLOY / "install.sh").read_text()
    for needle in ("set -euo pipefail", "--torch-wheel", "rerun-sdk<=0.39", "daemon-reload", "flightstack doctor",
                   "useradd", "/etc/flightstack/flightstack.toml"):
        assert needle in text, needle
    # not root: refuses with a clear message (and changes nothing)
    if os.geteuid() != 0:
        r = subprocess.run(["bash", str(DEPLOY / "install.sh")], capture_output=True, text=True, timeout=30)
        assert r.returncode == 1 and "run as root" in r.stderr


def test_readme_covers_jetson_essentials():
    text = (DEPLOY / "README.md").read_text()
    for needle in ("Python 3.10", "rerun-sdk<=0.39", "nvpmodel", "jetson_clocks", "mavlink-router",
                   "torch", ".rrd", "10-realtime.conf", "journalctl", "udpin://127.0.0.1:14540"):
        assert needle in text, needle

"""SITL flight against the mock autopilot's ArduCopter personality: `flightstack sitl --autopilot ardupilot`.

Real processes on 127.0.0.1 (mock ArduCopter over UDP MAVLink 2, perception and the onboard process over
Zenoh), judged on the autopilot's ground truth like tests/test_sitl.py does for PX4: GUIDED (decoded by the
onboard as its offboard mode), arm, MAV_CMD_NAV_TAKEOFF, track around the wall, NAV_LAND, disarmed by the land
detector. One real-time flight of about 20-40 s wall clock.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightstack.sitl.processes import free_port

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.timeout(240)]

REPO = Path(__file__).resolve().parents[1]


def _run_cli(cmd: list[str], tmp_path: Path, env: dict, timeout_s: float) -> tuple[subprocess.Popen, str, str]:
    """Run ``cmd`` with its output in files (not pipes: nothing can block the run), killed after ``timeout_s``."""
    out_path, err_path = tmp_path / "sitl.out", tmp_path / "sitl.err"
    with open(out_path, "w") as fo, open(err_path, "w") as fe:
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, text=True, env=env, cwd=REPO)
        try:
            proc.wait(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    return proc, out_path.read_text(), err_path.read_text()


def test_sitl_cli_ardupilot_wall_guided_takeoff_track_land(tmp_path, headless_cli_env):
    save = tmp_path / "out"
    res = tmp_path / "result.json"
    cmd = [sys.executable, "-m", "flightstack.cli", "sitl", "--scenario", "wall", "--autopilot", "ardupilot",
           "--headless", "--save", str(save), "--result-json", str(res), "--planner", "scale_admm",
           "--planner-option", "budget_s=0.06", "--zenoh-port", str(free_port(socket.SOCK_STREAM))]
    proc, out, err = _run_cli(cmd, tmp_path, headless_cli_env, 200)
    r = json.loads(res.read_text())
    work = save / "sitl"
    # the onboard process ran with the ArduPilot link profile, the autopilot with the ArduCopter personality
    assert 'autopilot = "ardupilot"' in (work / "onboard.toml").read_text()
    ap = json.loads((work / "autopilot" / "autopilot.json").read_text())
    assert ap["personality"] == "ardupilot", ap.get("personality")
    events = ap["events"]
    modes = [e["new"] for e in events if e["event"] == "mode"]
    assert modes[:1] == ["GUIDED"], modes  # the onboard selected GUIDED (its offboard mode) first
    kinds = [e["event"] for e in events]
    assert kinds.count("armed") == 1 and "takeoff_complete" in kinds, kinds
    assert ap["takeoffs_interrupted"] == 0  # the commander held its setpoints until the takeoff was complete
    assert ap["stream_rates_hz"]["LOCAL_POSITION_NED"] == pytest.approx(30.0)  # the onboard's stream requests
    assert ap["stream_rates_hz"]["ATTITUDE"] == pytest.approx(30.0)
    onboard_log = (work / "onboard.log").read_text()
    assert "TAKEOFF -> TRACK" in onboard_log and "command ('takeoff', " in onboard_log
    # outcome, not timing (issue 18): the setpoints never stopped long enough for ArduPilot's GUIDED timeout or a
    # failsafe; the gap itself stays in the record
    stops = [e for e in events if e["event"] == "guided_timeout" or e["event"].startswith("failsafe")]
    assert stops == [] and r["max_setpoint_gap_s"] is not None, stops
    # judged like the PX4 flight: collision-free by the exact test, goal reached, NAV_LAND, disarmed on landing
    assert r["collision"] is False, r["collision_event"]
    from sim.flight_io import load_trajectory, recheck

    rc = recheck(save)
    assert not rc.collision, rc.to_dict()
    pos = load_trajectory(save)["pos_enu"]
    assert pos[:, 2].max() > 0.8 and pos[-1, 2] < 0.1 and r["landed"]
    k = int(np.argmin(np.abs(pos[:, 1] - 5.0)))  # passed the wall (x -2.1..0.9, y 4.85..5.15, z 0..2) beside it
    assert pos[k, 0] > 0.9 or pos[k, 0] < -2.1 or pos[k, 2] > 2.0, pos[k]
    assert r["reached_goal"] and r["success"] and proc.returncode == 0, out + err[-3000:]
    assert "SUCCESS" in out
    assert modes[-1] == "LAND", modes  # MAV_CMD_NAV_LAND at the goal
    assert [e["reason"] for e in events if e["event"] == "disarmed"] == ["landed"]  # LAND: the land detector


def test_sitl_cli_ardupilot_refused_takeoff_is_aborted_on_the_ground(tmp_path, headless_cli_env):
    """The mock ArduCopter refuses NAV_TAKEOFF (its --deny-takeoff fault): the onboard process aborts at once (land
    command on the ground, exit 1, a message naming the refusal) instead of waiting out takeoff_timeout_s, and the
    vehicle never leaves the ground and ends disarmed."""
    save = tmp_path / "out"
    res = tmp_path / "result.json"
    cmd = [sys.executable, "-m", "flightstack.cli", "sitl", "--scenario", "wall", "--autopilot", "ardupilot",
           "--autopilot-arg=--deny-takeoff", "--headless", "--save", str(save), "--result-json", str(res),
           "--set", "mission.takeoff_timeout_s=60", "--zenoh-port", str(free_port(socket.SOCK_STREAM))]
    proc, out, err = _run_cli(cmd, tmp_path, headless_cli_env, 150)
    assert proc.returncode != 0, out + err[-3000:]
    r = json.loads(res.read_text())
    assert not r["success"] and r["collision"] is False
    work = save / "sitl"
    onboard_log = (work / "onboard.log").read_text()
    assert "takeoff refused by the autopilot (FAILED)" in onboard_log, onboard_log[-3000:]
    ap = json.loads((work / "autopilot" / "autopilot.json").read_text())
    kinds = [e["event"] for e in ap["events"]]
    assert "takeoff_denied" in kinds and "takeoff" not in kinds, kinds
    assert kinds.count("armed") == 1 and "disarmed" in kinds, kinds  # never re-armed; disarmed on the ground
    from sim.flight_io import load_trajectory

    pos = load_trajectory(save)["pos_enu"]
    assert pos[:, 2].max() < 0.2  # never left the ground
    # aborted at the refusal, not after the 60 s takeoff timeout
    t_arm = next(e["t_s"] for e in ap["events"] if e["event"] == "armed")
    t_disarm = next(e["t_s"] for e in ap["events"] if e["event"] == "disarmed")
    assert t_disarm - t_arm < 20.0, (t_arm, t_disarm)

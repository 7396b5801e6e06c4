"""Full SITL flights: mock PX4 autopilot (with its ground-truth feed), simulated perception and the onboard
process as separate processes on 127.0.0.1 (real UDP MAVLink, real Zenoh through the harness's hub), judged on
the autopilot's ground truth.

Each test is one short real-time flight of the `wall` scenario (about 20-45 s wall clock).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightstack.sitl import SitlResult, parse_fault, run_sitl
from flightstack.sitl.processes import free_port

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.timeout(240)]

PLANNER = "scale_admm"
PLANNER_OPTIONS = {"budget_s": 0.06}  # leaves room for the rest of the 100 ms loop on a loaded 2-core machine
REPO = Path(__file__).resolve().parents[1]


def fly(tmp_path: Path, *faults: str, overrides: dict | None = None, autopilot_args: list[str] | None = None,
        timeout_s: float = 120.0, pilot_start: bool = False) -> SitlResult:
    return run_sitl("wall", 0, planner=PLANNER, planner_options=dict(PLANNER_OPTIONS), overrides=overrides or {},
                    faults=[parse_fault(f) for f in faults], work=tmp_path / "work", timeout_s=timeout_s,
                    autopilot_args=list(autopilot_args or []), pilot_start=pilot_start, zenoh_port=0)


def transitions(r: SitlResult) -> list[str]:
    return [t["to"] for t in r.onboard_transitions]


def armed_events(r: SitlResult) -> list[dict]:
    return [e for e in r.autopilot_events if e["event"] == "armed"]


def assert_safe_end(r: SitlResult) -> None:
    """No collision (exact test on the ground truth), armed once, and the vehicle landed or holding.

    The resume-in-front-of-the-wall collisions these fault tests used to report as XFAIL (1 in 5 and 1 in 8 runs)
    had two causes, both fixed on 2026-12-13: the plant's motor mixer turned yaw demands into thrust surges (the
    vehicle climbed and rolled off its plan), and a stop request over the wall skipped the landing-spot relocation
    and landed on its top. Measured after the fixes: 0 collisions in 6 telemetry-freeze and 5 restart runs.
    """
    assert r.problems == [], r.problems
    assert len(armed_events(r)) == 1, armed_events(r)
    final = r.autopilot_final
    if final["landed_state"] != "ON_GROUND":
        assert final["mode"] in ("HOLD", "POSCTL", "OFFBOARD", "LAND"), final
        assert final["pos_enu_m"][2] > 0.3, final
    # a string, not the dict: pytest cuts a dict's repr at ~240 characters, and the position and phase matter
    assert r.collision is False, (
        f"collision {json.dumps(r.collision_event)}; tracking started at autopilot t = "
        f"{r.track_start_autopilot_t_s} s; faults {json.dumps(r.faults)}; autopilot modes "
        f"{[(e['t_s'], e['new']) for e in r.autopilot_events if e['event'] == 'mode']}")


def _onboard_log(r: SitlResult, name: str = "onboard.log") -> str:
    return (Path(r.work_dir) / name).read_text()


def test_sitl_cli_wall_takeoff_track_avoid_land(tmp_path, headless_cli_env):
    """`flightstack sitl` (the README's main job): reaches the goal around the wall, lands, no collision."""
    save = tmp_path / "out"
    res = tmp_path / "result.json"
    port = free_port(socket.SOCK_STREAM)
    cmd = [sys.executable, "-m", "flightstack.cli", "sitl", "--scenario", "wall", "--headless", "--save", str(save),
           "--result-json", str(res), "--planner", PLANNER, "--zenoh-port", str(port)]
    for k, v in PLANNER_OPTIONS.items():
        cmd += ["--planner-option", f"{k}={v}"]
    out_path, err_path = tmp_path / "sitl.out", tmp_path / "sitl.err"
    with open(out_path, "w") as fo, open(err_path, "w") as fe:  # files, not pipes: nothing can block the run
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, text=True, env=headless_cli_env, cwd=REPO)
        try:
            outside = _listen_as_outside_tool(f"tcp/127.0.0.1:{port}", proc)
            proc.wait(timeout=200)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    p = subprocess.CompletedProcess(cmd, proc.returncode, out_path.read_text(), err_path.read_text())
    out = p.stdout
    # an outside tool joined the session on the given port and heard perception, the truth feed and the onboard
    assert outside["obstacles"] > 50 and outside["truth"] > 50 and outside["state"] > 50, outside
    assert "collision: none" in out and "deadline misses" in out and "max setpoint gap" in out, out + p.stderr
    r = json.loads(res.read_text())
    # outcomes, not timings (issue 18): the setpoint stream never stopped long enough for the autopilot's
    # offboard-loss failsafe; the gap and the solve times stay in the record (benchmarks: tools/results/cpu_hog/)
    assert [e for e in r["autopilot_events"] if e["event"].startswith("failsafe")] == [], r["autopilot_events"]
    assert r["max_setpoint_gap_s"] is not None and r["solve_time_s"]["n"] > 20  # recorded: the planner planned
    # the three files of `fly --save`, re-checked independently from the files alone
    for f in ("flight.json", "trajectory.npz", "world.json"):
        assert (save / f).is_file(), f
    from sim.flight_io import load_trajectory, recheck

    rc = recheck(save)
    assert not rc.collision, rc.to_dict()
    traj = load_trajectory(save)
    pos = traj["pos_enu"]
    assert pos[:, 2].max() > 0.8  # took off
    assert pos[-1, 2] < 0.1 and r["landed"]  # landed
    assert r["success"] and p.returncode == 0, out + p.stderr[-3000:]
    # avoided the wall (x -2.1..0.9, y 4.85..5.15, z 0..2): passed y = 5 beside it
    k = int(np.argmin(np.abs(pos[:, 1] - 5.0)))
    assert pos[k, 0] > 0.9 or pos[k, 0] < -2.1 or pos[k, 2] > 2.0, pos[k]
    _check_bus_and_recording(r, save / "sitl" / "flight.rrd")
    assert r["reached_goal"] and r["nav_time_s"] is not None and np.isfinite(r["cost"])
    assert "SUCCESS" in out
    _check_phase_lines(out, r)
    # the 10 Hz loop's deadline misses are recorded, not asserted (a shared machine decides them; issue 18: 2.4 %
    # under background load failed the old < 1 % assertion on a flight that succeeded)
    assert r["loop_iterations"] > 0 and 0 <= r["deadline_misses"] <= r["loop_iterations"], r


def _check_phase_lines(out: str, r: dict) -> None:
    """The flight's phases were printed as they happened, in flight order, the verdict last, before the summary
    (``make demo`` runs this command: it is not silent for a minute)."""
    marks = ["sitl[uav1]: processes up", "sitl[uav1]: armed", "sitl[uav1]: takeoff", "sitl[uav1]: tracking\n",
             "m to the goal, ", "sitl[uav1]: landing", "sitl[uav1]: verdict: SUCCESS", "sitl wall seed 0 planner"]
    at = [out.find(m) for m in marks]
    assert all(i >= 0 for i in at) and at == sorted(at), list(zip(marks, at, strict=True))
    assert r["phases"][-1].startswith("sitl[uav1]: verdict: SUCCESS") and len(r["phases"]) >= 7, r["phases"]
    # progress while tracking: about every 2 s, the distance to the goal shrinking
    dist = [float(line.split(": ")[2].split(" m")[0]) for line in r["phases"] if "m to the goal" in line]
    assert len(dist) >= 2 and dist[-1] < dist[0], dist  # about 7 s of tracking


def _listen_as_outside_tool(endpoint: str, proc: subprocess.Popen, max_s: float = 200.0) -> dict:
    """A Zenoh client on the SITL's session endpoint counting uav1's obstacles, truth and state until ``proc``
    exits (bounded by ``max_s``)."""
    from flightstack.bus import open_session, zenoh_config

    counts = {"obstacles": 0, "truth": 0, "state": 0}

    def counter(name: str):
        def cb(_sample) -> None:
            counts[name] += 1
        return cb

    session = None
    t_end = time.monotonic() + max_s
    while session is None and proc.poll() is None and time.monotonic() < t_end:
        try:  # a client fails at open until the router listens
            session = open_session(zenoh_config("client", connect=[endpoint]))
        except Exception:  # noqa: BLE001 - zenoh's own error type; retried
            time.sleep(0.2)
    if session is None:
        return counts
    try:
        subs = [session.declare_subscriber(f"flightstack/uav1/{key}", counter(name))
                for name, key in (("obstacles", "obstacles"), ("truth", "sim/truth"), ("state", "state"))]
        while proc.poll() is None and time.monotonic() < t_end:
            time.sleep(0.2)
        for s in subs:
            s.undeclare()
    finally:
        session.close()
    return dict(counts)


def _check_bus_and_recording(r: dict, rrd_path: Path) -> None:
    bus = r["bus_received"]
    assert bus["snapshots"] > 50 and bus["state"] > 50 and bus["plan"] > 20, bus
    assert "TRACK" in bus["phases"] and bus["phases"][-1] in ("LAND", "DONE"), bus
    assert bus["truth"] > 50 and bus["obstacle_ids"] == ["wall"], bus
    # the obstacles came from the simulated perception: sensing box around the true pose at 10 Hz, for uav1
    perc = r["perception"]
    assert perc["config"]["vehicle"] == "uav1" and perc["config"]["rate_hz"] == 10.0, perc
    assert tuple(perc["config"]["sensing_box_m"]) == (20.0, 20.0, 6.0), perc
    assert perc["pose"]["key"] == "flightstack/uav1/sim/truth" and perc["counts"]["sent"] > 50, perc
    chunk = pytest.importorskip("rerun.chunk")
    entities = {c.entity_path for c in chunk.RrdReader(str(rrd_path)).stream()}
    for e in ("/world/vehicle", "/world/plan", "/events", "/world/obstacles/wall"):
        assert e in entities, sorted(entities)
    assert any(e.startswith("/metrics/") for e in entities), sorted(entities)


def test_sitl_telemetry_freeze_stale_obstacles_link_loss_and_return(tmp_path):
    # a telemetry freeze at speed now brakes on the planner (the mission clock runs while braking), so the flight
    # reaches the goal sooner: the faults are packed closer (each one 1 s or more after the last one's recovery)
    r = fly(tmp_path, "telemetry-freeze@2:1", "obstacle-loss@5:1.5", "link-loss@8.5:4", "telemetry-stale@14.5:1",
            timeout_s=150.0)
    tr = transitions(r)
    i = 0
    # the obstacle loss is met by the stale-obstacle failsafe, or by a planner failsafe already braking among the
    # last plan's obstacles when the data goes stale (which of the two depends on the timing of the plans after
    # the telemetry freeze's braking)
    for faults in (("telemetry_timeout",), ("stale_obstacles", "planner"), ("link_lost",), ("telemetry_timeout",)):
        i = min((tr.index(f"FAILSAFE/{f}", i) for f in faults if f"FAILSAFE/{f}" in tr[i:]), default=-1)
        assert i >= 0, (faults, tr)
        assert "TRACK/none" in tr[i:], (faults, tr)  # resumed tracking after each fault cleared
        i += 1
    assert r.relay["down_replayed"] > 10  # the stale replay happened (and was detected: 2nd telemetry_timeout)
    # the autopilot's own offboard-loss failsafe held the vehicle; we re-entered OFFBOARD afterwards
    modes = [(e["new"], e["source"]) for e in r.autopilot_events if e["event"] == "mode"]
    assert ("HOLD", "failsafe") in modes and modes.index(("HOLD", "failsafe")) < len(modes) - 1
    assert r.relay["down_dropped"] > 0 and r.relay["up_dropped"] > 0
    assert r.landed and r.onboard_exit_code in (0, 1)
    assert "flightstack run: " in _onboard_log(r).splitlines()[-1]
    assert_safe_end(r)


def test_sitl_pilot_start_then_pilot_mode_change_stops_commanding(tmp_path):
    """mission.start = 'pilot' (the deployed default): we never arm or select OFFBOARD ourselves; the pilot does.
    Then the pilot switches to POSCTL mid-track: we stop commanding at once and never take control back."""
    r = fly(tmp_path, "pilot-mode@3:POSCTL", "sigterm@7", pilot_start=True)
    cmds = [c["cmd"] for c in r.onboard_commands]
    assert ["arm"] not in cmds and ["set_mode", "offboard"] not in cmds, cmds
    assert "waiting for the pilot" in _onboard_log(r)
    tr = transitions(r)
    assert "FAILSAFE/pilot_override" in tr, tr
    t_mode = next(e["t_s"] for e in r.autopilot_events if e["event"] == "mode" and e["new"] == "POSCTL")
    sp = np.asarray(r.setpoint_t)
    # the mock shows a mode change with its next 1 Hz HEARTBEAT, as PX4 does (up to ~1.03 s later, measured):
    # we stop within a loop tick or two of learning it
    late = sp[sp > t_mode + 1.05 + 0.3]
    assert late.size == 0, f"{late.size} setpoints arrived after the pilot took over (first at {late[:1]})"
    t_over = next(t["t"] for t in r.onboard_transitions if t["to"] == "FAILSAFE/pilot_override")
    assert not [c for c in r.onboard_commands if c["t"] > t_over + 0.5], r.onboard_commands
    assert r.onboard_exit_code == 0 and "pilot has control" in r.onboard_outcome
    final = r.autopilot_final
    assert final["mode"] == "POSCTL" and final["armed"] and final["landed_state"] != "ON_GROUND"
    assert_safe_end(r)


def test_sitl_crash_restart_in_air_resumes_without_rearming_then_sigterm_lands(tmp_path):
    """A crash 1.5 s into tracking (about 0.7 m along at about 1 m/s, 4 m short of the wall), a restart that
    resumes in the air, and SIGTERM 1.5 s after the restarted process resumed tracking (a fault after "restart"
    counts from there).

    The crash is early on purpose. Until its offboard-loss failsafe (COM_OF_LOSS_T, 1 s) PX4 flies the last
    setpoint, feed-forward included, and the link-loss guard trims the feed-forward only on plan steps at or below
    1.5 m/s (README). The crash at 3 s used before came about 2 m short of the wall at 1.6-1.8 m/s, above that
    limit: the vehicle ran on 0.7-1.25 m past the last setpoint (22 runs here: it stopped about 0.5 m short of the
    wall or drifted up over it), and one CI run hit the wall at autopilot t = 8.3 s, inside that crash window
    (its output does not show on which side of the crash). That is the documented uncovered case, a link loss at
    flight speed, not the restart logic this test is about.

    The SIGTERM comes while the resumed flight speeds towards the wall (1.0-4.6 m/s in 16 runs), so it also
    covers the stop request's braking on the planner: with the bare hold it had before, the vehicle overshot
    into the wall in 2 of 5 runs.
    """
    r = fly(tmp_path, "restart@1.5", "sigterm@1.5", overrides={"failsafe.on_restart_in_air": "resume"},
            autopilot_args=["--failsafe-hold", "30"])
    log2 = _onboard_log(r, "onboard2.log")
    assert "already in the air" in log2 and "resumed tracking after restart" in log2, log2[-2000:]
    cmds = [c["cmd"][0] for c in r.onboard_commands]  # the restarted process's commands
    assert "arm" not in cmds and "takeoff" not in cmds and "land" in cmds, cmds
    tr = transitions(r)
    assert "TRACK/none" in tr and tr[-1] == "DONE/none", tr
    # SIGTERM while tracking: hold, then land (unless the resumed flight had already landed at the goal)
    assert "FAILSAFE/stop_requested" in tr or "goal" in r.onboard_outcome, tr
    assert r.onboard_exit_code == 0 and ("stop request" in r.onboard_outcome or "goal" in r.onboard_outcome)
    assert r.landed and not r.autopilot_final["armed"]
    assert_safe_end(r)


def test_sitl_unsafe_plans_hold_then_land(tmp_path):
    """Every plan fails the safety threshold: the vehicle holds (FAILSAFE planner), then lands after the hold
    timeout; the process exits with a clear non-zero code."""
    r = fly(tmp_path, overrides={"planner.min_plan_alpha": 1000.0, "failsafe.hold_timeout_s": 3.0})
    tr = transitions(r)
    assert "FAILSAFE/planner" in tr and "LAND/none" in tr, tr
    assert r.onboard_exit_code == 1 and r.landed
    log = _onboard_log(r)
    assert "consecutive fallback or unsafe plans" in log and "held 3 s in FAILSAFE (planner)" in log
    assert log.splitlines()[-1] == "flightstack run: landed (held 3 s in FAILSAFE (planner)) (exit 1)"
    assert_safe_end(r)


def test_sitl_wall_with_a_cpu_hog_on_one_core(tmp_path):
    """Issue 18: a real busy process on one core from the start of tracking (``--fault cpu-hog@0:1``); the flight
    still reaches the goal around the wall, lands, no contact. Outcomes only: the loop's misses and solve times are
    recorded (tools/results/cpu_hog/)."""
    r = fly(tmp_path, "cpu-hog@0:1")
    assert_safe_end(r)
    assert r.reached_goal and r.landed and r.success, (r.onboard_outcome, r.phases[-3:])
    started = [f for f in r.faults if f["kind"] == "cpu-hog"]
    ended = [f for f in r.faults if f["kind"] == "restore" and f["arg"] == "cpu-hog"]
    assert len(started) == 1 and len(started[0]["pids"]) == 1, r.faults
    assert len(ended) == 1 and ended[0]["pids"] == started[0]["pids"] and ended[0]["cpu_s"] > 1.0, r.faults
    assert not Path(f"/proc/{started[0]['pids'][0]}").exists()  # stopped with the flight

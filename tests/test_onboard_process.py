"""The onboard process as a program: `flightstack run` (config errors, --check, sd_notify from the real loop,
SIGTERM), `flightstack doctor` against a real mock autopilot and a real Zenoh publisher, and the loop's helpers."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from flightstack.cli import main as cli_main
from flightstack.commands.sitl import free_port
from flightstack.onboard.loop import CommandWorker, plan_problem, rpy_from_quat_wxyz
from flightstack.onboard.mission import Mission, MissionError, load_mission, mission_from_dict, save_mission
from flightstack.planners.base import Plan, PlanStatus

REPO = Path(__file__).resolve().parents[1]


def _mission(tmp_path: Path) -> Path:
    from flightstack.onboard.mission import mission_from_scenario
    from sim.world import make_scenario

    return save_mission(mission_from_scenario(make_scenario("wall", 0)), tmp_path / "mission.json")


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    for key, sub in (("HOME", "home"), ("XDG_CONFIG_HOME", "home/.config"), ("XDG_DATA_HOME", "home/.local/share")):
        (tmp_path / sub).mkdir(parents=True, exist_ok=True)
        env[key] = str(tmp_path / sub)
    env["OMP_NUM_THREADS"] = "1"
    env.pop("NOTIFY_SOCKET", None)
    env.update(extra)
    return env


def _config(tmp_path: Path, text: str = "") -> Path:
    port = free_port()
    p = tmp_path / "onboard.toml"
    p.write_text(f'[link]\nurl = "udpin://127.0.0.1:{port}"\n[mission]\nfile = "mission.json"\n'
                 f'[obstacles]\nconnect = []\n{text}')
    return p


# ------------------------------------------------------------------------------------------ flightstack run
def test_run_rejects_bad_config_with_the_key_named(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[timing]\nloop_hz = -1\n")
    assert cli_main(["run", "--config", str(bad)]) == 2
    assert "timing.loop_hz: -1.0 out of range" in capsys.readouterr().err
    _mission(tmp_path)
    cfg = _config(tmp_path, "[planner]\nname = 'scale_admm'\n")
    (tmp_path / "mission.json").write_text('{"schema": "nope"}')
    assert cli_main(["run", "--config", str(cfg)]) == 2
    assert "mission.json.schema: 'nope'" in capsys.readouterr().err


def test_run_check_and_print_config(tmp_path, capsys):
    _mission(tmp_path)
    cfg = _config(tmp_path)
    assert cli_main(["run", "--config", str(cfg), "--check"]) == 0
    assert "mission 'wall'" in capsys.readouterr().out
    assert cli_main(["run", "--config", str(cfg), "--print-config"]) == 0
    out = capsys.readouterr().out
    assert "[failsafe]" in out and 'on_sigterm = "land"' in out


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_run_notifies_systemd_from_the_loop_and_stops_on_sigterm(tmp_path):
    """A real `flightstack run` process with NOTIFY_SOCKET: READY=1, STATUS, WATCHDOG=1 pings while it waits for
    the autopilot, STOPPING=1 and exit 0 on SIGTERM (on the ground: nothing to land)."""
    _mission(tmp_path)
    cfg = _config(tmp_path, "[record]\nsummary_path = 'summary.json'\n")
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(0.2)
    env = _env(tmp_path, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="800000")
    proc = subprocess.Popen([sys.executable, "-m", "flightstack.cli", "run", "--config", str(cfg)], env=env,
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    msgs: list[tuple[float, str]] = []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                msgs.append((time.monotonic(), sock.recv(4096).decode()))
            pings = [t for t, m in msgs if m == "WATCHDOG=1"]
            if len(pings) >= 5:
                break
            assert proc.poll() is None, proc.communicate()
        ready = [m for _, m in msgs if m.startswith("READY=1")]
        assert ready and "phase WAIT_LINK" in ready[0], msgs
        pings = [t for t, m in msgs if m == "WATCHDOG=1"]
        assert len(pings) >= 5, msgs
        assert max(np.diff(pings)) < 0.8, np.diff(pings)  # within WatchdogSec
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        try:
            while True:
                msgs.append((time.monotonic(), sock.recv(4096).decode()))
        except TimeoutError:
            pass
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        sock.close()
    assert proc.returncode == 0, err[-2000:]
    assert any(m.startswith("STOPPING=1") for _, m in msgs), msgs
    assert "stopped on request" in err
    assert "stop requested (SIGTERM, #1)" in err  # logged by the loop, not inside the signal handler
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["exit_code"] == 0 and s["phase"] == "DONE" and s["sd_notify"]["errors"] == 0
    assert s["px4_events"] == {"n": 0, "unknown": 0, "errors": 0, "by_name": {}}  # PX4 EVENT counts (none here)


# ------------------------------------------------------------------------------------------ doctor
def test_doctor_reports_bad_config_in_plain_words(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nautopilot = 'inav'\n")
    assert cli_main(["doctor", "--config", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "FAIL  config" in out and "link.autopilot: 'inav' is not one of" in out


def test_doctor_no_autopilot_fails_link(tmp_path, capsys):
    _mission(tmp_path)
    cfg = _config(tmp_path)
    rc = cli_main(["doctor", "--config", str(cfg), "--timeout", "0.5", "--skip-zenoh", "--skip-planner"])
    out = capsys.readouterr().out
    assert rc == 1 and "FAIL  mavlink" in out and "no HEARTBEAT from system 1" in out and "within 0.5 s" in out
    assert "ok  torch" in out and "ok  mission" in out


@pytest.mark.sitl
@pytest.mark.timeout(60)
def test_doctor_with_mock_autopilot_and_zenoh_publisher(tmp_path, capsys):
    from flightstack.bus import ObstaclePublisher, open_session, zenoh_config
    from flightstack.geometry import Polytope
    from sim.autopilot import AutopilotConfig, MockAutopilot

    _mission(tmp_path)
    ob_port, ap_port, z_port = free_port(), free_port(), free_port(socket.SOCK_STREAM)
    cfg = tmp_path / "onboard.toml"
    cfg.write_text(f'[link]\nurl = "udpin://127.0.0.1:{ob_port}"\n[mission]\nfile = "mission.json"\n'
                   f'[obstacles]\nsource = "zenoh"\nconnect = ["tcp/127.0.0.1:{z_port}"]\n')
    ap = MockAutopilot(AutopilotConfig(listen_port=ap_port, send_port=ob_port, record=False))
    ap.open()
    t_ap = threading.Thread(target=ap.run, kwargs={"duration_s": 30.0}, daemon=True)
    t_ap.start()
    session = open_session(zenoh_config(listen=[f"tcp/127.0.0.1:{z_port}"]))
    stop = threading.Event()

    def publish() -> None:
        with ObstaclePublisher(session, "uav0") as pub:
            while not stop.is_set():
                pub.publish([Polytope.box((1, 1, 1), (3, 3, 1))], stamp_s=time.time(), ids=["box"])
                stop.wait(0.1)

    t_pub = threading.Thread(target=publish, daemon=True)
    t_pub.start()
    try:
        rc = cli_main(["doctor", "--config", str(cfg), "--timeout", "3", "--skip-planner"])
    finally:
        stop.set()
        t_pub.join(2)
        session.close()
        ap.stop()
        t_ap.join(5)
    out = capsys.readouterr().out
    assert "ok  mavlink  HEARTBEAT from system 1 (autopilot type 12)" in out, out
    assert "telemetry: position" in out and "obstacles arriving: 1" in out, out
    assert rc == 0, out


# ------------------------------------------------------------------------------------------ loop helpers
def _plan(status=PlanStatus.CONVERGED, min_alpha=2.0, nan=False) -> Plan:
    s = np.zeros((5, 9))
    if nan:
        s[2, 0] = np.nan
    return Plan(t0_s=0.0, dt_s=0.1, states=s, inputs=np.zeros((4, 4)), status=status, min_alpha=min_alpha)


def test_plan_problem_rejects_unusable_plans():
    assert plan_problem(_plan(), 1.0) is None
    assert plan_problem(_plan(PlanStatus.FALLBACK_BRAKE, min_alpha=0.5), 1.0) is None  # the planner's safe fallback
    assert "unsafe" in plan_problem(_plan(min_alpha=0.9), 1.0)
    assert "failed" in plan_problem(_plan(PlanStatus.FAILED), 1.0)
    assert "non-finite" in plan_problem(_plan(nan=True), 1.0)
    assert "not a Plan" in plan_problem(None, 1.0)
    p = _plan()
    p.dt_s = 0.0
    assert "bad timing" in plan_problem(p, 1.0)


def test_rpy_from_quat_matches_the_link_frames():
    from flightstack.link.frames import euler_zyx_from_quat, quat_from_euler_zyx

    rng = np.random.default_rng(0)
    for _ in range(50):
        r, p, y = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-3, 3)
        q = quat_from_euler_zyx(r, p, y)
        np.testing.assert_allclose(rpy_from_quat_wxyz(q), [r, p, y], atol=1e-9)
        np.testing.assert_allclose(rpy_from_quat_wxyz(q), np.asarray(euler_zyx_from_quat(q)).ravel(), atol=1e-9)


def test_command_worker_runs_off_thread_dedups_and_survives_errors():
    calls = []
    gate = threading.Event()

    def execute(cmd):
        calls.append((threading.current_thread().name, cmd))
        gate.wait(1.0)
        if cmd == ("boom",):
            raise RuntimeError("no ack")
        return "ACCEPTED"

    w = CommandWorker(execute)
    w.start()
    assert w.submit(("arm",))
    assert not w.submit(("arm",))  # still pending: not queued twice
    assert w.submit(("boom",))
    gate.set()
    deadline = time.monotonic() + 3
    while not w.idle() and time.monotonic() < deadline:
        time.sleep(0.01)
    w.stop()
    assert [c for _, c in calls] == [("arm",), ("boom",)]
    assert all(name == "command-worker" for name, _ in calls)
    assert w.n_failed == 1 and "no ack" in w.results[-1][2]
    assert w.last_result["arm"] == "ACCEPTED" and "no ack" in w.last_result["boom"]


def test_mission_roundtrip_and_validation(tmp_path):
    p = _mission(tmp_path)
    m = load_mission(p)
    assert isinstance(m, Mission) and m.name == "wall" and len(m.obstacles) == 1
    assert m.obstacles[0].name == "wall"
    np.testing.assert_allclose(m.goal_enu_m, [0, 10, 1])
    assert math.isclose(m.nearest_time_s(np.array([0.0, 5.0, 1.0])), 4.0, abs_tol=0.15)
    d = json.loads(p.read_text())
    for mutate, needle in [
        (lambda d: d.pop("reference"), "reference: expected an object"),
        (lambda d: d["reference"].pop("t_s"), "reference.t_s: missing"),
        (lambda d: d.update(goal_enu_m=[0, 1]), "goal_enu_m: expected 3 finite numbers"),
        (lambda d: d.update(time_limit_s=-1), "time_limit_s: expected a positive number"),
        (lambda d: d["obstacles"][0].update(b=[1.0]), "obstacles[0]"),
        (lambda d: d["reference"]["t_s"].reverse(), "strictly increasing"),
    ]:
        dd = json.loads(json.dumps(d))
        mutate(dd)
        with pytest.raises(MissionError, match=needle.replace("[", r"\[").replace("]", r"\]")):
            mission_from_dict(dd)
    with pytest.raises(MissionError, match="not valid JSON"):
        (tmp_path / "x.json").write_text("{")
        load_mission(tmp_path / "x.json")


def test_run_reports_a_link_that_cannot_be_opened(tmp_path, capsys):
    _mission(tmp_path)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        cfg = tmp_path / "busy.toml"
        cfg.write_text(f'[link]\nurl = "udpin://127.0.0.1:{port}"\n[obstacles]\nconnect = []\n'
                       '[planner]\noptions = { horizon = 4 }\n')
        assert cli_main(["run", "--config", str(cfg)]) == 4
    assert "flightstack run: cannot start:" in capsys.readouterr().err


def test_run_reports_bad_planner_options(tmp_path, capsys):
    _mission(tmp_path)
    cfg = _config(tmp_path, "[planner]\noptions = { horizonn = 4 }\n")
    assert cli_main(["run", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "cannot create planner 'scale_admm'" in err and "horizonn" in err

"""Mock autopilot fault injection (seeded drops, latency, telemetry freeze, pilot mode change, deny-arm).

The autopilot runs in a thread of this process here (same code path as the CLI process, real UDP sockets on
127.0.0.1), which keeps these tests short; the process-level behaviour is covered by test_autopilot_px4.py.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from flightstack.link.clock import TimesyncEstimator
from flightstack.link.commander import Commander, MavResult
from flightstack.link.connection import MavlinkConnection
from flightstack.link.profiles import FlightMode
from flightstack.planners.base import TrajectorySetpoint
from sim.autopilot import AutopilotConfig, AutopilotConfigError, MockAutopilot
from sim.autopilot_faults import DelayLine, FaultConfig, FaultConfigError

pytestmark = pytest.mark.sitl


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Running:
    def __init__(self, faults: FaultConfig, **cfg):
        p_on, p_ap = _free_udp_port(), _free_udp_port()
        self.ap = MockAutopilot(AutopilotConfig(listen_port=p_ap, send_port=p_on, **cfg), faults)
        self.ap.open()
        self.thread = threading.Thread(target=self.ap.run, kwargs={"duration_s": 60.0}, daemon=True)
        self.cmd = Commander(MavlinkConnection(f"udpin://127.0.0.1:{p_on}"), timesync_hz=10.0)

    def __enter__(self):
        self.thread.start()
        self.cmd.start()
        self.cmd.wait_heartbeat(timeout_s=10.0)
        return self.ap, self.cmd

    def __exit__(self, *exc):
        self.cmd.close()
        self.ap.stop()
        self.thread.join(timeout=5.0)
        assert not self.thread.is_alive()


def test_fault_config_validation():
    for kw, name in [({"drop_rate": 1.0}, "drop_rate"), ({"latency_s": -1.0}, "latency_s"),
                     ({"freeze_telemetry": (2.0, 1.0)}, "freeze_telemetry"), ({"freeze_mode": "x"}, "freeze_mode"),
                     ({"pilot_mode_change": (-1.0, "POSCTL")}, "pilot_mode_change")]:
        with pytest.raises(FaultConfigError, match=name):
            FaultConfig(**kw)


def test_delay_line_is_seeded_and_ordered():
    def run(seed):
        d = DelayLine(0.3, 0.1, 0.05, np.random.default_rng(seed))
        for i in range(1000):
            d.push(i * 0.001, i)
        return d.n_dropped, d.pop_due(10.0)

    (n1, a), (n2, b), (n3, _) = run(1), run(1), run(2)
    assert n1 == n2 and a == b and n1 != n3
    assert 240 < n1 < 360 and len(a) == 1000 - n1
    d = DelayLine(0.0, 0.2, 0.0, np.random.default_rng(0))
    d.push(0.0, "x")
    assert d.pop_due(0.19) == [] and d.pop_due(0.2) == ["x"]


def test_latency_and_drops_are_survived_with_retries():
    faults = FaultConfig(drop_rate=0.25, latency_s=0.05, seed=3)
    with _Running(faults) as (ap, cmd):
        cmd.timesync = TimesyncEstimator(max_rtt_ns=2_000_000_000)
        t0 = time.monotonic()
        # 25 % drops each way: a round trip fails with p = 1 - 0.75^2 = 0.44, so the default 4 attempts miss with
        # p = 0.44^4 = 3.7 % per request (20 % for six: the flaky failure this test had); 9 attempts: 0.06 %
        results = [cmd.request_message("HOME_POSITION", timeout_s=0.5, retries=8) for _ in range(6)]
        assert all(r.accepted for r in results)
        assert any(r.attempts > 1 for r in results) or ap._in.n_dropped + ap._out.n_dropped > 0
        assert time.monotonic() - t0 >= 6 * 0.1  # every round trip pays 2 x 50 ms
        time.sleep(1.5)
        rtt = cmd.timesync.rtt_ns
        assert rtt is not None and 0.09e9 < rtt < 0.5e9
    s = ap.summary()
    share = (s["packets"]["out_dropped"] + s["packets"]["in_dropped"]) / (s["packets"]["out"] + s["packets"]["in"])
    assert 0.18 < share < 0.32


def test_telemetry_freeze_silent_and_stale():
    with _Running(FaultConfig(freeze_telemetry=(1.0, 2.0), freeze_mode="silent")) as (ap, cmd):
        while ap.t_s < 1.3:
            time.sleep(0.05)
        tel = cmd.telemetry()
        assert tel.position_age_s > 0.25 and tel.heartbeat_age_s < 1.5  # heartbeats keep flowing
        cmd.wait_for(lambda t: t.position_age_s < 0.1, 3.0, "telemetry back after the freeze")
    with _Running(FaultConfig(freeze_telemetry=(1.0, 2.0), freeze_mode="stale")) as (ap, cmd):
        while ap.t_s < 1.2:
            time.sleep(0.05)
        t_a = cmd.telemetry().t_boot_s
        time.sleep(0.4)
        tel = cmd.telemetry()
        assert tel.position_age_s < 0.1 and tel.t_boot_s == t_a  # fresh packets, frozen content and stamp
        cmd.wait_for(lambda t: t.t_boot_s > 2.0, 3.0, "timestamps move again")


def test_pilot_mode_change_and_deny_arm():
    with _Running(FaultConfig(pilot_mode_change=(2.5, "POSCTL"))) as (ap, cmd):
        sp = TrajectorySetpoint(pos_enu_m=(0.0, 0.0, 1.0), yaw_rad=0.0)
        end = time.monotonic() + 1.6
        while time.monotonic() < end:
            cmd.send_trajectory_setpoint(sp)
            time.sleep(0.05)
        assert cmd.set_mode(FlightMode.OFFBOARD).accepted
        assert cmd.arm().accepted
        while ap.t_s < 3.0:
            cmd.send_trajectory_setpoint(sp)
            time.sleep(0.05)
        tel = cmd.wait_for(lambda t: t.mode == FlightMode.POSCTL, 2.0, "pilot switch to POSCTL")
        assert tel.armed
        # the pilot has control: offboard setpoints no longer move the vehicle
        z0 = ap.plant.state.pos_enu_m[2]
        for _ in range(10):
            cmd.send_trajectory_setpoint(TrajectorySetpoint(pos_enu_m=(0.0, 0.0, 3.0)))
            time.sleep(0.05)
        assert abs(ap.plant.state.pos_enu_m[2] - z0) < 0.2
    assert any(e["event"] == "mode" and e["source"] == "pilot" for e in ap.events)
    with _Running(FaultConfig(deny_arm=True)) as (ap, cmd):
        assert cmd.arm().result == MavResult.DENIED
        assert not cmd.telemetry().armed


def test_tilt_limit_option_reaches_the_plant_and_is_validated():
    ap = MockAutopilot(AutopilotConfig(max_tilt_deg=30.0))
    assert ap.plant.max_tilt_rad == pytest.approx(np.radians(30.0))
    assert MockAutopilot().plant.max_tilt_rad == pytest.approx(np.radians(45.0))  # PX4's MPC_TILTMAX_AIR
    for bad in (0.0, 90.0, float("nan")):
        with pytest.raises(AutopilotConfigError, match="max_tilt_deg"):
            AutopilotConfig(max_tilt_deg=bad)


def test_cli_rejects_bad_options_and_handles_sigint(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "flightstack.cli", "sim-autopilot", "--drop-rate", "1.5"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "drop_rate" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "flightstack.cli", "sim-autopilot", "--max-tilt", "95"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "max_tilt_deg" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "flightstack.cli", "sim-autopilot", "--start", "1,2"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--start" in bad.stderr
    import signal

    p_ap, p_on = _free_udp_port(), _free_udp_port()
    proc = subprocess.Popen([sys.executable, "-m", "flightstack.cli", "sim-autopilot", "--listen-port", str(p_ap),
                             "--send-port", str(p_on), "--save", str(tmp_path), "--wind=0.5,0,0", "--start", "1",
                             "2", "0"], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()  # printed once the socket is open
        assert "listening on 127.0.0.1" in line
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert (tmp_path / "trajectory.npz").exists()
    import json

    summary = json.loads((tmp_path / "autopilot.json").read_text())
    assert summary["config"]["start_enu_m"] == [1.0, 2.0, 0.0]
    assert summary["config"]["wind_enu_mps"] == [0.5, 0.0, 0.0]
    assert summary["final"]["pos_enu_m"][:2] == pytest.approx([1.0, 2.0], abs=1e-3)  # on the ground, disarmed


def test_truth_close_is_bounded_so_a_hung_session_cannot_keep_the_autopilot_alive():
    """The autopilot saves its record before closing the Zenoh truth feed, and gives that close a bounded time."""
    import threading

    from flightstack.commands.sim_autopilot import _close_within

    release = threading.Event()
    t0 = time.monotonic()
    assert _close_within(lambda: release.wait(10.0), 0.2) is False  # hangs: reported after the bound
    assert time.monotonic() - t0 < 2.0
    release.set()
    assert _close_within(lambda: None, 1.0) is True

"""Mock PX4 autopilot as a real process, driven over real UDP MAVLink 2 by flightstack.link.Commander.

Every wait is bounded; the autopilot process is stopped with SIGTERM (and must save its record).
"""

from __future__ import annotations

import json
import math
import socket
import time
from collections import Counter

import numpy as np
import pytest

from flightstack.link import messages as msgs
from flightstack.link.commander import Commander, MavResult
from flightstack.link.connection import MavlinkConnection
from flightstack.link.profiles import FlightMode, LandedState
from flightstack.planners.base import TrajectorySetpoint
from sim.autopilot import autopilot_process

pytestmark = pytest.mark.sitl

START_TIMEOUT_S = 30.0  # process start (imports) on a loaded 2-core CI machine


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stream(cmd: Commander, sp: TrajectorySetpoint, duration_s: float, hz: float = 20.0) -> None:
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        cmd.send_trajectory_setpoint(sp)
        time.sleep(1.0 / hz)


class _Streamer:
    """Streams a setpoint at 20 Hz from a thread while the test waits on telemetry."""

    def __init__(self, cmd: Commander, sp: TrajectorySetpoint):
        import threading

        self.cmd, self.sp = cmd, sp
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.cmd.send_trajectory_setpoint(self.sp)
            self._stop.wait(0.05)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(timeout=2.0)


@pytest.fixture
def link(tmp_path):
    p_on, p_ap = _free_udp_port(), _free_udp_port()
    save = tmp_path / "flight"

    def start(*extra: str):
        ctx = autopilot_process(p_ap, p_on, save_dir=save, extra_args=extra, log_path=tmp_path / "autopilot.log")
        proc = ctx.__enter__()
        conn = MavlinkConnection(f"udpin://127.0.0.1:{p_on}")
        cmd = Commander(conn, timesync_hz=5.0).start()
        started.append((ctx, cmd, proc))
        cmd.wait_heartbeat(timeout_s=START_TIMEOUT_S)
        return cmd, proc

    started: list = []
    yield start, save, tmp_path
    for ctx, cmd, _ in started:
        cmd.close()
        ctx.__exit__(None, None, None)


def test_handshake_commands_and_refusals(link):
    start, _, tmp_path = link
    cmd, proc = start()
    hb = cmd.wait_heartbeat(timeout_s=1.0)
    assert (hb.mav_type, hb.autopilot, hb.system_id, hb.component_id) == (2, 12, 1, 1)  # quadrotor, PX4
    assert hb.base_mode & 1 and not hb.armed
    tel = cmd.wait_for(lambda t: t.valid and t.landed_state != LandedState.UNDEFINED, 5.0, "first telemetry")
    assert tel.mode == FlightMode.HOLD and tel.landed_state == LandedState.ON_GROUND
    np.testing.assert_allclose(tel.pos_enu_m, 0.0, atol=1e-6)

    # request message: AUTOPILOT_VERSION and HOME_POSITION come back
    assert cmd.request_message("AUTOPILOT_VERSION").accepted
    assert cmd.request_message("HOME_POSITION").accepted
    cmd.wait_for(lambda t: cmd.last_message("AUTOPILOT_VERSION") is not None and t.home_enu_m is not None, 3.0,
                 "version + home")
    ver = cmd.last_message("AUTOPILOT_VERSION")[1]
    assert ver.capabilities & 8192 and ver.capabilities & 128  # MAVLink 2, SET_POSITION_TARGET_LOCAL_NED
    assert ver.capabilities & 64 and not ver.capabilities & 256  # SET_ATTITUDE_TARGET; no GLOBAL_INT target
    assert cmd.telemetry().home_altitude_amsl_m == pytest.approx(488.0)
    assert cmd.request_message(9999).result == MavResult.UNSUPPORTED

    # message interval: LOCAL_POSITION_NED to 10 Hz, counted over 2 s
    counts: Counter = Counter()
    cmd.add_listener(lambda m: counts.update([type(m).__name__]))
    assert cmd.set_message_interval("LOCAL_POSITION_NED", 10.0).accepted
    time.sleep(0.3)
    counts.clear()
    time.sleep(2.0)
    assert 14 <= counts["LocalPosition"] <= 26, counts
    assert counts["Attitude"] >= 60  # still at the default 50 Hz

    # disarmed, every mode change is accepted (PX4, measured), OFFBOARD without setpoints too; arming is not
    assert cmd.set_mode(FlightMode.OFFBOARD).accepted
    cmd.wait_for(lambda t: t.mode == FlightMode.OFFBOARD, 2.5, "OFFBOARD while disarmed")
    assert cmd.arm().result == MavResult.DENIED  # no offboard signal
    assert cmd.set_mode(FlightMode.LAND).accepted
    cmd.wait_for(lambda t: t.mode == FlightMode.LAND, 2.5, "LAND mode")
    assert cmd.arm().result == MavResult.DENIED
    assert cmd.command_long(246, (1.0,)).result == MavResult.UNSUPPORTED  # reboot: not supported
    sp = TrajectorySetpoint.hold(np.zeros(3), 0.0)
    with _Streamer(cmd, sp):
        _stream(cmd, sp, 0.1)  # one setpoint is the offboard signal (COM_OF_LOSS_T)
        assert cmd.set_mode(FlightMode.OFFBOARD).accepted
        tel = cmd.wait_for(lambda t: t.mode == FlightMode.OFFBOARD, 2.5, "OFFBOARD")
        # arming in OFFBOARD with a live stream, then disarm on the ground: the mode stays OFFBOARD (PX4)
        assert cmd.arm().accepted
        cmd.wait_for(lambda t: t.armed, 2.5, "armed")
        assert cmd.disarm().accepted
        tel = cmd.wait_for(lambda t: not t.armed, 2.5, "disarmed")
        assert tel.mode == FlightMode.OFFBOARD
    # TIMESYNC answered (5 Hz requests from the commander): offset estimate, small RTT
    assert cmd.timesync.synced and cmd.timesync.rtt_ns < 50e6
    assert cmd.decoder.n_rejected == 0
    assert proc.poll() is None


def test_offboard_flight_failsafe_land_and_record(link):
    start, save, tmp_path = link
    cmd, proc = start("--failsafe-hold", "1.0")
    target = np.array([1.0, 2.0, 1.5])  # ENU: 1 m east, 2 m north, 1.5 m up
    sp = TrajectorySetpoint(pos_enu_m=tuple(target), yaw_rad=0.5)
    raw_local: list = []
    cmd.add_listener(lambda m: raw_local.append(m) if isinstance(m, msgs.LocalPosition) else None)
    with _Streamer(cmd, sp):
        time.sleep(1.5)
        assert cmd.set_mode(FlightMode.OFFBOARD).accepted
        assert cmd.arm().accepted
        tel = cmd.wait_for(lambda t: np.linalg.norm(t.pos_enu_m - target) < 0.1 and abs(t.yaw_rad - 0.5) < 0.05
                           and np.linalg.norm(t.vel_enu_mps) < 0.2, 10.0, "reach the target")
        assert tel.armed and tel.in_air and tel.landed_state == LandedState.IN_AIR
        assert cmd.disarm().result == MavResult.DENIED  # not in the air without force
        t_stop = time.monotonic()
    # setpoint loss -> failsafe hold (COM_OF_LOSS_T = 1 s), then land after 1 s, then disarm
    tel = cmd.wait_for(lambda t: t.mode == FlightMode.HOLD, 3.0, "failsafe hold")
    # COM_OF_LOSS_T (1 s) + up to one heartbeat period (the mode shows with the next regular beat, as on PX4)
    assert 0.8 <= time.monotonic() - t_stop <= 3.5
    assert np.linalg.norm(tel.pos_enu_m - target) < 0.3
    cmd.wait_for(lambda t: t.mode == FlightMode.LAND, 3.0, "failsafe land")
    tel = cmd.wait_for(lambda t: not t.armed, 10.0, "land and disarm")
    assert tel.pos_enu_m[2] < 0.05 and tel.landed_state == LandedState.ON_GROUND
    np.testing.assert_allclose(tel.pos_enu_m[:2], target[:2], atol=0.3)

    # SIGTERM -> the record is written
    proc.terminate()
    assert proc.wait(timeout=10) == 0
    with np.load(save / "trajectory.npz") as d:
        t, pos, q = d["t"], d["pos_enu"], d["quat_wxyz"]
        sp_t = d["setpoint_t"]
    assert t.ndim == 1 and pos.shape == (t.size, 3) and q.shape == (t.size, 4)
    np.testing.assert_allclose(np.diff(t), 0.005, atol=1e-9)
    assert pos[:, 2].min() >= 0.0
    assert abs(pos[:, 2].max() - 1.5) < 0.3
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    assert sp_t.size > 30 and np.all(np.diff(sp_t) > 0)
    summary = json.loads((save / "autopilot.json").read_text())
    assert summary["offboard_loss_failsafes"] == 1
    assert summary["setpoint_max_gap_offboard_s"] < 0.5
    assert summary["final"]["armed"] is False
    kinds = [e["event"] for e in summary["events"]]
    assert kinds.index("failsafe") < kinds.index("failsafe_action") < kinds.index("disarmed")


@pytest.mark.slow
def test_takeoff_and_land_commands(link):
    start, _, _ = link
    cmd, _ = start()
    assert cmd.request_message("HOME_POSITION").accepted
    cmd.wait_for(lambda t: math.isfinite(t.home_altitude_amsl_m), 3.0, "home")
    assert cmd.takeoff(altitude_rel_m=2.0).result == MavResult.ACCEPTED
    cmd.wait_for(lambda t: t.mode == FlightMode.TAKEOFF, 2.0, "TAKEOFF mode")
    assert cmd.arm().accepted
    tel = cmd.wait_for(lambda t: t.mode == FlightMode.HOLD and t.armed, 8.0, "takeoff complete -> HOLD")
    assert abs(tel.pos_enu_m[2] - 2.0) < 0.15 and tel.in_air
    assert cmd.land().accepted
    tel = cmd.wait_for(lambda t: t.landed_state == LandedState.LANDING, 2.0, "landing")
    tel = cmd.wait_for(lambda t: not t.armed, 10.0, "landed and disarmed")
    assert tel.pos_enu_m[2] < 0.05

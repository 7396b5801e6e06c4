"""flightstack.link with ArduCopter: ATTITUDE decoding, the ArduCopter profile, and the Commander flying the
mock autopilot's ArduCopter personality (a real process over UDP on 127.0.0.1; every wait bounded)."""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.link import frames
from flightstack.link import messages as msgs
from flightstack.link import profiles as pf
from flightstack.link.commander import Commander
from flightstack.link.connection import MavlinkConnection, mavlink_dialect
from flightstack.planners.base import TrajectorySetpoint
from sim.autopilot import autopilot_process

FM, LS = pf.FlightMode, pf.LandedState
START_TIMEOUT_S = 30.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)


@settings(max_examples=40, deadline=None)
@given(roll=st.floats(-1.2, 1.2), pitch=st.floats(-1.2, 1.2), yaw=angles)
def test_attitude_decodes_like_attitude_quaternion(roll, pitch, yaw):
    mav = mavlink_dialect()
    q_ned = frames.quat_from_euler_zyx(roll, pitch, yaw)
    dec = msgs.MessageDecoder()
    a = dec.decode(mav.MAVLink_attitude_message(1234, roll, pitch, yaw, 0.1, -0.2, 0.3))
    b = dec.decode(mav.MAVLink_attitude_quaternion_message(1234, *q_ned, 0.1, -0.2, 0.3, [0.0] * 4))
    assert isinstance(a, msgs.Attitude) and isinstance(b, msgs.Attitude)
    assert min(np.abs(a.quat_wxyz - b.quat_wxyz).max(), np.abs(a.quat_wxyz + b.quat_wxyz).max()) < 1e-6
    np.testing.assert_allclose(a.omega_flu_radps, b.omega_flu_radps, atol=1e-6)
    assert a.t_boot_s == pytest.approx(1.234)
    # the ENU yaw of the decoded attitude is the NED heading converted
    assert float(frames.wrap_pi(frames.yaw_from_quat(a.quat_wxyz) - frames.yaw_ned_to_enu(yaw))) == \
        pytest.approx(0.0, abs=1e-6)


def test_attitude_with_nan_is_rejected_and_counted():
    mav = mavlink_dialect()
    dec = msgs.MessageDecoder()
    assert dec.decode(mav.MAVLink_attitude_message(1, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)) is None
    assert dec.n_rejected == 1 and any(k.startswith("ATTITUDE:") for k in dec.rejected)


def test_arducopter_profile_modes_and_stream_requests():
    p = pf.ArduCopterProfile()
    assert p.custom_mode(FM.OFFBOARD) == 4 and p.decode_mode(4) == FM.OFFBOARD  # GUIDED is our mode
    assert p.decode_mode(5) == FM.HOLD and p.decode_mode(9) == FM.LAND and p.decode_mode(17) == FM.BRAKE
    assert p.decode_mode(4, base_mode=0) == FM.UNKNOWN  # no custom-mode flag: not an ArduPilot mode report
    assert p.decode_mode(8) == FM.UNKNOWN
    assert p.set_mode_command(FM.OFFBOARD).params[:2] == (1.0, 4.0)
    assert p.takeoff_params(1.5, 488.0)[6] == 1.5  # relative altitude, home AMSL unused
    assert p.setpoints_end_takeoff and not pf.PX4Profile().setpoints_end_takeoff
    mav = mavlink_dialect()
    names = [n for n, _ in p.stream_requests]
    assert {"ATTITUDE", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"} <= set(names)
    for name, rate in p.stream_requests:
        assert getattr(mav, f"MAVLink_{name.lower()}_message", None) is not None and 0 < rate <= 50
    assert pf.PX4Profile().stream_requests == ()


class _Streamer:
    def __init__(self, cmd: Commander) -> None:
        self.cmd, self.sp = cmd, None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.sp is not None:
                self.cmd.send_trajectory_setpoint(self.sp)
            self._stop.wait(0.05)

    def __enter__(self) -> _Streamer:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join(timeout=2.0)


@pytest.mark.sitl
@pytest.mark.slow
def test_commander_flies_the_arducopter_personality(tmp_path):
    p_on, p_ap = _free_udp_port(), _free_udp_port()
    save = tmp_path / "flight"
    with autopilot_process(p_ap, p_on, save_dir=save, extra_args=("--personality", "ardupilot"),
                           log_path=tmp_path / "autopilot.log") as proc:
        conn = MavlinkConnection(f"udpin://127.0.0.1:{p_on}")
        with Commander(conn, timesync_hz=2.0) as cmd:
            hb = cmd.wait_heartbeat(timeout_s=START_TIMEOUT_S)
            assert hb.autopilot == pf.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert isinstance(cmd.profile, pf.ArduCopterProfile)
            # attitude from ATTITUDE (ATTITUDE_QUATERNION is not streamed) and the landed state from
            # EXTENDED_SYS_STATE, which the commander asked for
            tel = cmd.wait_for(lambda t: t.valid and t.landed_state == LS.ON_GROUND, 5.0, "telemetry + landed state")
            assert cmd.last_message("ATTITUDE_QUATERNION") is None and cmd.n_stream_requests >= 3
            assert tel.mode == FM.STABILIZED and abs(tel.yaw_rad) < 0.05
            with _Streamer(cmd) as streamer:
                streamer.sp = TrajectorySetpoint.hold(tel.pos_enu_m, 0.0)
                assert cmd.set_mode(FM.OFFBOARD).accepted  # GUIDED: no setpoint stream needed, but harmless
                cmd.wait_for(lambda t: t.mode == FM.OFFBOARD, 2.0, "GUIDED")
                assert cmd.arm().accepted
                cmd.wait_for(lambda t: t.armed, 2.0, "armed")
                # the streamer keeps sending while the takeoff runs: the commander holds those setpoints back
                streamer.sp = TrajectorySetpoint.hold((0.0, 0.0, 1.2), 0.0)
                held0 = cmd.n_setpoints_held
                assert cmd.takeoff(1.2).accepted
                tel = cmd.wait_for(lambda t: t.landed_state == LS.IN_AIR, 10.0, "takeoff complete")
                assert abs(tel.pos_enu_m[2] - 1.2) < 0.2 and cmd.n_setpoints_held - held0 >= 5
                time.sleep(0.3)
                assert not cmd.setpoints_held()
                streamer.sp = TrajectorySetpoint.hold((1.5, 0.0, 1.2), 0.0)
                tel = cmd.wait_for(lambda t: np.linalg.norm(t.pos_enu_m - np.array([1.5, 0.0, 1.2])) < 0.15, 10.0,
                                   "guided setpoint reached")
                streamer.sp = None
            assert cmd.land().accepted
            cmd.wait_for(lambda t: t.mode == FM.LAND, 2.0, "LAND")
            cmd.wait_for(lambda t: not t.armed and t.landed_state == LS.ON_GROUND, 12.0, "landed and disarmed")
            assert cmd.decoder.n_rejected == 0
        proc.terminate()
        proc.wait(timeout=10.0)
    summary = json.loads((save / "autopilot.json").read_text())
    assert summary["takeoffs_interrupted"] == 0
    # the commander's stream requests took effect (ArduPilot's default groups run at 10 Hz in the mock)
    rates = summary["stream_rates_hz"]
    assert rates["LOCAL_POSITION_NED"] == pytest.approx(30.0) and rates["ATTITUDE"] == pytest.approx(30.0)
    assert rates["EXTENDED_SYS_STATE"] == pytest.approx(5.0)
    assert summary["final"]["landed_state"] == "ON_GROUND"
    assert [e.get("reason") for e in summary["events"] if e["event"] == "disarmed"] == ["landed"]


class _RecordingConn:
    """Stands in for MavlinkConnection in a unit test of the commander's stream upkeep (records sends)."""

    url = "test://"
    closed = False

    def __init__(self) -> None:
        self.sent: list[tuple] = []

    def send(self, name: str, *args: object) -> None:
        self.sent.append((name, *args))

    def close(self) -> None:
        self.closed = True


def test_stream_requests_wait_for_the_autopilot_and_repeat_while_too_slow():
    conn = _RecordingConn()
    cmd = Commander(conn, profile=pf.ArduCopterProfile(), target_system=1)  # not started: no threads
    mav = mavlink_dialect()
    ids = {int(getattr(mav, f"MAVLINK_MSG_ID_{n}")): n for n, _ in cmd.profile.stream_requests}
    t = 1000.0
    cmd._keep_streams(t)
    assert conn.sent == []  # nothing heard from the autopilot yet: a request now could go nowhere
    cmd._hb_time = t
    cmd._keep_streams(t)
    reqs = [s for s in conn.sent if s[0] == "command_long" and s[3] == 511]
    assert sorted(ids[int(s[5])] for s in reqs) == sorted(ids.values())
    assert {ids[int(s[5])]: s[6] for s in reqs}["LOCAL_POSITION_NED"] == pytest.approx(1e6 / 30.0)
    conn.sent.clear()
    cmd._keep_streams(t + 1.0)
    assert conn.sent == []  # not again before STREAM_REQUEST_RETRY_S
    # 2 s later: LOCAL_POSITION_NED came at 10 Hz (the request was lost), the others at their rates
    cmd._rx_counts = {"LOCAL_POSITION_NED": 20, "ATTITUDE": 60, "EXTENDED_SYS_STATE": 10, "SYS_STATUS": 4}
    cmd._hb_time = t + 2.1
    cmd._keep_streams(t + 2.1)
    assert [ids[int(s[5])] for s in conn.sent] == ["LOCAL_POSITION_NED"]
    # an autopilot that caps the rate: after STREAM_REQUEST_MAX_TRIES the commander accepts the slower stream
    from flightstack.link.commander import STREAM_REQUEST_MAX_TRIES

    now = t + 2.1
    for k in range(1, 3 * STREAM_REQUEST_MAX_TRIES):
        now += 2.1
        cmd._hb_time = now
        cmd._rx_counts = {"LOCAL_POSITION_NED": 20 + 21 * k, "ATTITUDE": 60 + 63 * k,
                          "EXTENDED_SYS_STATE": 10 + 11 * k, "SYS_STATUS": 4 + 5 * k}
        cmd._keep_streams(now)
    n_lpn = sum(1 for s in conn.sent if ids[int(s[5])] == "LOCAL_POSITION_NED")
    assert n_lpn + 1 == STREAM_REQUEST_MAX_TRIES and len(conn.sent) == n_lpn  # + the first request (cleared)

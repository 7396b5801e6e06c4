"""SET_ATTITUDE_TARGET (quaternion + thrust) through the mock autopilot drives the plant in attitude mode."""

from __future__ import annotations

import math
import socket
import threading
import time

import pytest

from flightstack.link import frames
from flightstack.link.commander import Commander, LinkTimeoutError
from flightstack.link.connection import MavlinkConnection
from flightstack.link.profiles import FlightMode
from flightstack.planners.base import TrajectorySetpoint
from sim.autopilot import AutopilotConfig, MockAutopilot

pytestmark = pytest.mark.sitl


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stream_att(cmd, q, thrust, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        cmd.send_attitude_target(q, thrust)
        time.sleep(0.05)


def test_attitude_offboard_climbs_and_tilts():
    p_on, p_ap = _free_udp_port(), _free_udp_port()
    ap = MockAutopilot(AutopilotConfig(listen_port=p_ap, send_port=p_on))
    ap.open()
    th = threading.Thread(target=ap.run, kwargs={"duration_s": 30.0}, daemon=True)
    cmd = Commander(MavlinkConnection(f"udpin://127.0.0.1:{p_on}"))
    try:
        with pytest.raises(LinkTimeoutError, match="HEARTBEAT"):  # no autopilot heard yet (it is not running)
            cmd.send_trajectory_setpoint(TrajectorySetpoint.hold((0.0, 0.0, 1.0), 0.0))  # never blocks
        th.start()
        cmd.wait_heartbeat(timeout_s=10.0)
        level = frames.quat_from_euler_zyx(0.0, 0.0, 0.0)
        _stream_att(cmd, level, 0.5, 1.5)  # hover thrust (MPC_THR_HOVER = 0.5) while on the ground
        assert cmd.set_mode(FlightMode.OFFBOARD).accepted
        assert cmd.arm().accepted
        _stream_att(cmd, level, 0.6, 1.5)  # 20 % above hover: climbs
        tel = cmd.telemetry()
        assert tel.pos_enu_m[2] > 0.5 and tel.vel_enu_mps[2] > 0.5 and tel.in_air
        # roll +0.2 rad about the forward (east) axis: the FLU z axis tilts to the south (-y ENU)
        roll = frames.quat_from_euler_zyx(0.2, 0.0, 0.0)
        _stream_att(cmd, roll, 0.5 / math.cos(0.2), 1.5)
        tel = cmd.telemetry()
        assert tel.vel_enu_mps[1] < -0.5
        assert abs(frames.euler_zyx_from_quat(tel.quat_wxyz)[0] - 0.2) < 0.05
        assert cmd.telemetry().mode == FlightMode.OFFBOARD
    finally:
        cmd.close()
        ap.stop()
        if th.ident is not None:
            th.join(timeout=5.0)
    assert not ap.decoder.n_rejected and not ap.rejected

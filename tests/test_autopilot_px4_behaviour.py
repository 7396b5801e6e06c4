"""The mock PX4 behaves as real PX4 SIH was measured to (tools/results/px4_sitl/behaviour.md, docs/px4-vs-mock.md):
OFFBOARD entry rule, two COMMAND_ACKs per DO_SET_MODE, heartbeat timing (no extra beat on a change), base_mode,
the mode after disarm, ODOMETRY frames. Raw pymavlink against the mock in this process, real UDP on loopback."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import profiles as pf
from sim.autopilot import AutopilotConfig, MockAutopilot

pytestmark = pytest.mark.sitl
ACC, TMP = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
PX4 = pf.PX4Profile()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Client:
    """A bare pymavlink GCS that records every message with its arrival time (monotonic)."""

    def __init__(self, port: int, ap_port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245)
        self.ap = ("127.0.0.1", ap_port)
        self.msgs: list[tuple[float, object]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._rx, daemon=True)
        self._t.start()

    def _rx(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() != "BAD_DATA":
                with self._lock:
                    self.msgs.append((time.monotonic(), m))

    def send(self, name: str, *args: object) -> float:
        msg = getattr(self.conn.mav, f"{name}_encode")(*args)
        buf = msg.pack(self.conn.mav)
        self.conn.port.sendto(buf, self.ap)
        return time.monotonic()

    def of(self, mtype: str, since: float = 0.0) -> list[tuple[float, object]]:
        with self._lock:
            return [(t, m) for t, m in self.msgs if m.get_type() == mtype and t >= since]

    def wait(self, pred, timeout_s: float, what: str):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                for t, m in self.msgs:
                    if pred(t, m):
                        return t, m
            time.sleep(0.01)
        raise AssertionError(f"{what}: not within {timeout_s} s")

    def command(self, cmd: int, *p: float) -> float:
        p7 = list(p) + [0.0] * (7 - len(p))
        return self.send("command_long", 1, 1, cmd, 0, *p7)

    def set_mode(self, mode: pf.FlightMode) -> tuple[float, list[int]]:
        c = PX4.set_mode_command(mode)
        t0 = self.command(c.command, *c.params)
        time.sleep(0.3)
        return t0, [m.result for _, m in self.of("COMMAND_ACK", t0) if m.command == c.command]

    def setpoint(self, n: int = 1, hz: float = 20.0, up_m: float = 0.0) -> None:
        for _ in range(n):
            self.send("set_position_target_local_ned", 0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b0000_1001_1111_1000,
                      0.0, 0.0, -up_m, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
            time.sleep(1.0 / hz)

    def mode_after(self, t: float, timeout_s: float = 2.5) -> tuple[pf.FlightMode, object]:
        _, hb = self.wait(lambda tt, m: tt > t and m.get_type() == "HEARTBEAT", timeout_s, "heartbeat")
        return PX4.decode_mode(hb.custom_mode, hb.base_mode), hb

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=1.0)
        self.conn.close()


@pytest.fixture
def px4(request):
    p_client, p_ap = _free_udp_port(), _free_udp_port()
    kw = getattr(request, "param", {})
    ap = MockAutopilot(AutopilotConfig(listen_port=p_ap, send_port=p_client, record=False, **kw))
    ap.open()
    th = threading.Thread(target=ap.run, kwargs={"duration_s": 60.0}, daemon=True)
    th.start()
    c = _Client(p_client, p_ap)
    c.wait(lambda t, m: m.get_type() == "HEARTBEAT", 5.0, "first heartbeat")
    yield ap, c
    ap.stop()
    th.join(timeout=5.0)
    c.close()


def test_offboard_entry_acks_and_base_mode_as_px4(px4):
    ap, c = px4
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    # disarmed, no setpoint at all: accepted (PX4: "always allow mode change while disarmed"), two ACKs
    t0, acks = c.set_mode(pf.FlightMode.OFFBOARD)
    assert acks == [ACC, ACC]
    mode, hb = c.mode_after(t0)
    assert mode == pf.FlightMode.OFFBOARD and hb.base_mode == 17 and hb.system_status == mavlink.MAV_STATE_UNINIT
    _, acks = c.set_mode(pf.FlightMode.HOLD)
    assert acks == [ACC, ACC]
    # armed (in HOLD), no setpoint: ACCEPTED from the receiver, then TEMPORARILY_REJECTED, mode stays
    t_arm = c.command(arm, 1.0)
    _, ack = c.wait(lambda t, m: t > t_arm and m.get_type() == "COMMAND_ACK" and m.command == arm, 2.0, "arm ACK")
    assert ack.result == ACC
    t0, acks = c.set_mode(pf.FlightMode.OFFBOARD)
    assert acks == [ACC, TMP]
    assert c.mode_after(t0)[0] == pf.FlightMode.HOLD
    # a stale setpoint (2 s old > COM_OF_LOSS_T): refused. Judged on the mock's clock: a process stalled on this
    # loaded machine reads both packets at once, and then (like PX4 under CPU steal) sees a fresh setpoint
    c.setpoint(1)
    time.sleep(2.0)
    _, acks = c.set_mode(pf.FlightMode.OFFBOARD)
    t_cmd = [e["t_s"] for e in ap.events if e["event"] == "command" and e["command"] == 176][-1]
    age_s = t_cmd - ap._sp_last_s
    assert acks == [ACC, TMP if age_s > ap.cfg.offboard_loss_timeout_s else ACC], age_s
    # ONE fresh setpoint is enough (measured: 1, 2, 5 setpoints or one 0.5 s old: accepted)
    c.setpoint(1)
    t0, acks = c.set_mode(pf.FlightMode.OFFBOARD)
    assert acks == [ACC, ACC]
    c.setpoint(10)
    mode, hb = c.mode_after(t0)
    assert mode == pf.FlightMode.OFFBOARD and hb.base_mode == 145 and hb.system_status == mavlink.MAV_STATE_ACTIVE


@pytest.mark.parametrize("px4", [{"mode_ack_twice": False}], indirect=True)
def test_single_mode_ack_switch(px4):
    _, c = px4
    _, acks = c.set_mode(pf.FlightMode.POSCTL)
    assert acks == [ACC]


def test_heartbeat_timing_no_extra_beat_and_armed_flag_lag():
    """On the mock's own clock (stepped here, no wall clock: a loaded machine cannot bend it)."""
    p_client, p_ap = _free_udp_port(), _free_udp_port()
    ap = MockAutopilot(AutopilotConfig(listen_port=p_ap, send_port=p_client, record=False))
    ap.open()
    gcs = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    try:
        change_t = []
        for k in range(7 * 200):  # 7 s at the 200 Hz plant rate
            if k % 200 == 137 and 1 <= k // 200 <= 4:  # arm, disarm, ... at 0.685 s into each second
                m = gcs.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, float(not ap.armed),
                                            0, 0, 0, 0, 0, 0)
                m._header = mavlink.MAVLink_header(m.id, srcSystem=245, srcComponent=190)
                ap._handle(m)
                change_t.append(ap.t_s)
            ap._tick()
    finally:
        ap.conn.close()
    assert [e["event"] for e in ap.events if e["event"] in ("armed", "disarmed")] == ["armed", "disarmed"] * 2
    beats = np.asarray(ap.heartbeat_times_s)
    dt = np.diff(beats)
    # no extra beat on the four arming changes; every interval 1.008 s + |N(0, 4 ms)| on 5 ms plant steps
    # (PX4 SIH idle, measured: median 1.010 s, p95 1.013-1.015 s, max 1.015-1.028 s)
    assert dt.size == 6 and dt.min() >= 1.005 - 1e-9 and dt.max() <= 1.035, dt
    assert abs(float(np.mean(dt)) - 1.0112) < 0.006
    # the armed flag shows with the next regular beat: 0-1.03 s after the command, not at once
    lags = [float(beats[beats > t][0] - t) for t in change_t]
    assert all(0.0 < lag <= 1.035 for lag in lags) and max(lags) > 0.2, lags


def test_mode_after_landing_from_offboard_stays_offboard_and_odometry_ned(px4):
    ap, c = px4
    sp = threading.Event()

    def stream():
        while not sp.is_set():
            c.setpoint(1, up_m=1.0)

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    try:
        time.sleep(0.2)
        _, acks = c.set_mode(pf.FlightMode.OFFBOARD)
        assert acks[-1] == ACC
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        c.wait(lambda t, m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.8, 8.0, "climb to 1 m")
    finally:
        sp.set()
        th.join(timeout=2.0)
    t_cmd = c.command(mavlink.MAV_CMD_NAV_LAND)
    t_dis, _ = c.wait(lambda t, m: t > t_cmd and m.get_type() == "HEARTBEAT" and not m.base_mode & 128, 20.0,
                      "landed and disarmed")
    mode, hb = c.mode_after(t_dis - 0.01)
    assert mode == pf.FlightMode.OFFBOARD and hb.base_mode == 17  # PX4: back to the user's mode, not LOITER
    od = c.of("ODOMETRY")[-1][1]
    assert od.frame_id == mavlink.MAV_FRAME_LOCAL_NED and od.child_frame_id == mavlink.MAV_FRAME_LOCAL_NED
    # the velocity is LOCAL_POSITION_NED's (NED), not rotated into the body
    t_od = c.of("ODOMETRY")[-1][0]
    lp = min(c.of("LOCAL_POSITION_NED"), key=lambda x: abs(x[0] - t_od))[1]
    np.testing.assert_allclose([od.vx, od.vy, od.vz], [lp.vx, lp.vy, lp.vz], atol=0.1)


def test_skipping_ahead_after_the_mock_fell_behind_is_no_setpoint_gap():
    """A mock that got no CPU for seconds jumps its clock to the wall clock; the setpoints kept arriving on the
    link meanwhile, so the offboard-loss check must not count the skipped time (it did: a loaded 2-core machine's
    flights failed on a 2 s 'gap' the link never had). A real gap after the jump still counts."""
    p_client, p_ap = _free_udp_port(), _free_udp_port()
    ap = MockAutopilot(AutopilotConfig(listen_port=p_ap, send_port=p_client, record=False))
    ap.open()
    try:
        for _ in range(200):  # 1 s of plant time
            ap._tick()
        ap._on_setpoint()
        t_sp = ap.t_s
        ap._skip_ahead(t_sp + 2.5)  # 2.5 s behind: jump
        assert ap.t_s >= t_sp + 2.5 - ap.dt_s
        assert ap._stream_ok()  # the last setpoint is as recent as it was before the jump
        gap_before = ap.t_s - ap._sp_last_s
        assert gap_before <= 0.01
        for _ in range(int(1.2 / ap.dt_s)):  # then 1.2 s with no setpoint at all: a real loss
            ap._tick()
        assert not ap._stream_ok()
    finally:
        ap.conn.close()

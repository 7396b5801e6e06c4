"""Mock autopilot with the ArduCopter personality as a real process, driven by a raw pymavlink client over UDP.

The client is a plain ground station (system 255) built on pymavlink's mavutil, not our Commander: it checks
the wire format itself (heartbeat fields, mode numbers, COMMAND_ACKs, ArduPilot's stream groups). Every wait is
bounded; the autopilot is stopped with SIGTERM and must save its record.
"""

from __future__ import annotations

import json
import math
import socket
import time

import numpy as np
import pytest

from flightstack.link import frames
from flightstack.link.connection import mavlink_dialect, mavutil_module
from sim.autopilot import AutopilotConfig, AutopilotConfigError, MockAutopilot, autopilot_process
from sim.autopilot_ardupilot import copter_mode_number
from sim.autopilot_faults import FaultConfig

START_TIMEOUT_S = 30.0  # process start (imports) on a loaded 2-core CI machine
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_TYPE_QUADROTOR = 2
ACCEPTED, UNSUPPORTED, FAILED = 0, 3, 4
CUSTOM, GUIDED_FLAG, STABILIZE_FLAG, MANUAL_FLAG, ARMED_FLAG = 1, 8, 16, 64, 128
STABILIZE, GUIDED, LOITER, LAND = 0, 4, 5, 9
ON_GROUND, IN_AIR, TAKEOFF_STATE, LANDING = 1, 2, 3, 4
POS_ONLY, VEL_ONLY = 3576, 3527  # type_mask values from "Copter Commands in Guided Mode"


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Gcs:
    """A minimal raw MAVLink 2 ground station on 127.0.0.1 (pymavlink mavutil, udpin)."""

    def __init__(self, port: int) -> None:
        mavutil = mavutil_module()
        self.mavlink = mavutil.mavlink
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.latest: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def close(self) -> None:
        self.m.close()

    def pump(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.recv(timeout_s=min(0.05, max(end - time.monotonic(), 0.001)))

    def recv(self, timeout_s: float = 0.05):
        msg = self.m.recv_match(blocking=True, timeout=timeout_s)
        if msg is not None and msg.get_type() != "BAD_DATA":
            t = msg.get_type()
            self.latest[t] = msg
            self.counts[t] = self.counts.get(t, 0) + 1
        return msg

    def wait(self, pred, timeout_s: float, what: str):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self.recv()
            if msg is not None and pred(msg):
                return msg
        raise AssertionError(f"{what}: not seen within {timeout_s} s (latest {sorted(self.latest)})")

    def heartbeat(self, timeout_s: float = 3.0):
        return self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, timeout_s, "heartbeat")

    def command(self, command: int, *params: float, timeout_s: float = 2.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(1, 1, command, 0, *p)
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s,
                        f"COMMAND_ACK for {command}")
        return int(ack.result)

    def set_mode(self, number: int) -> int:
        return self.command(176, 1.0, float(number))

    def wait_mode(self, number: int, timeout_s: float = 3.0):
        return self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == number, timeout_s,
                         f"heartbeat custom_mode {number}")

    def wait_armed(self, armed: bool, timeout_s: float = 3.0):
        return self.wait(lambda m: m.get_type() == "HEARTBEAT" and bool(m.base_mode & ARMED_FLAG) == armed,
                         timeout_s, f"armed={armed}")

    def landed_state(self, state: int, timeout_s: float):
        return self.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == state, timeout_s,
                         f"landed_state {state}")

    def param_set(self, name: str, value: float) -> None:
        self.m.mav.param_set_send(1, 1, name.encode(), float(value), 9)
        self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name and m.param_value == value, 2.0,
                  f"PARAM_VALUE {name}")

    def position_target(self, mask: int, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0) -> None:
        self.m.mav.set_position_target_local_ned_send(0, 1, 1, 1, mask, x, y, z, vx, vy, vz, 0, 0, 0, 0, 0)

    def local_position(self):
        return self.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", 2.0, "LOCAL_POSITION_NED")


@pytest.fixture
def ardupilot(tmp_path):
    p_gcs, p_ap = _free_udp_port(), _free_udp_port()
    save = tmp_path / "flight"
    ctx = autopilot_process(p_ap, p_gcs, save_dir=save, extra_args=("--personality", "ardupilot"),
                            log_path=tmp_path / "autopilot.log")
    proc = ctx.__enter__()
    gcs = Gcs(p_gcs)
    try:
        gcs.wait(lambda m: m.get_type() == "HEARTBEAT", START_TIMEOUT_S, "first heartbeat")
        yield gcs, proc, save
    finally:
        gcs.close()
        ctx.__exit__(None, None, None)


def _summary(proc, save) -> dict:
    proc.terminate()
    proc.wait(timeout=10.0)
    return json.loads((save / "autopilot.json").read_text())


@pytest.mark.sitl
def test_heartbeat_modes_acks_and_streams(ardupilot):
    gcs, proc, save = ardupilot
    hb = gcs.heartbeat()
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (MAV_TYPE_QUADROTOR,
                                                                                 MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 1)
    assert hb.custom_mode == STABILIZE and hb.system_status == 3  # boots in STABILIZE, STANDBY while landed
    assert hb.base_mode & (CUSTOM | STABILIZE_FLAG | MANUAL_FLAG) == CUSTOM | STABILIZE_FLAG | MANUAL_FLAG
    assert not hb.base_mode & (ARMED_FLAG | GUIDED_FLAG)

    # ArduPilot's default groups: ATTITUDE (EXTRA1), LOCAL_POSITION_NED + GLOBAL_POSITION_INT (POSITION),
    # SYS_STATUS (EXT_STAT); ATTITUDE_QUATERNION and EXTENDED_SYS_STATE only on request
    gcs.counts.clear()
    gcs.pump(1.5)
    for name in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SYS_STATUS"):
        assert gcs.counts.get(name, 0) >= 2, (name, gcs.counts)
    assert "ATTITUDE_QUATERNION" not in gcs.counts and "EXTENDED_SYS_STATE" not in gcs.counts, gcs.counts
    att = gcs.latest["ATTITUDE"]
    assert abs(att.roll) < 0.05 and abs(att.pitch) < 0.05
    assert gcs.command(511, 31.0, 50_000.0) == ACCEPTED  # ATTITUDE_QUATERNION at 20 Hz
    assert gcs.command(511, 245.0, 200_000.0) == ACCEPTED  # EXTENDED_SYS_STATE at 5 Hz
    gcs.landed_state(ON_GROUND, 2.0)
    gcs.counts.clear()
    gcs.pump(1.0)
    assert 12 <= gcs.counts.get("ATTITUDE_QUATERNION", 0) <= 28, gcs.counts
    # REQUEST_DATA_STREAM: POSITION group off, then the message interval of one member back on
    gcs.m.mav.request_data_stream_send(1, 1, 6, 0, 0)
    gcs.pump(0.3)
    gcs.counts.clear()
    gcs.pump(1.0)
    assert "LOCAL_POSITION_NED" not in gcs.counts and "GLOBAL_POSITION_INT" not in gcs.counts, gcs.counts
    assert gcs.command(511, 32.0, 100_000.0) == ACCEPTED
    gcs.local_position()
    # HOME_POSITION on request (REQUEST_MESSAGE and GET_HOME_POSITION), AUTOPILOT_VERSION
    assert gcs.command(512, 242.0) == ACCEPTED
    gcs.wait(lambda m: m.get_type() == "HOME_POSITION", 2.0, "HOME_POSITION")
    assert gcs.command(410) == ACCEPTED
    assert gcs.command(512, 148.0) == ACCEPTED
    ver = gcs.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 2.0, "AUTOPILOT_VERSION")
    assert ver.capabilities & 8192 and ver.capabilities & 128 and ver.flight_sw_version >> 24 == 4
    # TIMESYNC request answered with our ts1
    gcs.m.mav.timesync_send(0, 123456789)
    ts = gcs.wait(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 123456789, 2.0, "TIMESYNC reply")
    assert ts.tc1 > 0

    # modes: DO_SET_MODE (param2 = copter mode) and the SET_MODE message (ACKed as command 11)
    assert gcs.set_mode(GUIDED) == ACCEPTED
    gcs.wait_mode(GUIDED)
    gcs.m.mav.set_mode_send(1, CUSTOM, LOITER)
    ack = gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 11, 2.0, "SET_MODE ack")
    assert ack.result == ACCEPTED
    gcs.wait_mode(LOITER)
    assert gcs.set_mode(8) == FAILED  # there is no copter mode 8
    assert gcs.command(176, 0.0, float(GUIDED)) == UNSUPPORTED  # no custom-mode flag
    assert gcs.command(246, 1.0) == UNSUPPORTED  # reboot: not simulated
    # a guided target outside GUIDED is ignored (no reply, no motion)
    gcs.position_target(POS_ONLY, 0.0, 0.0, -2.0)
    # arming: refused in LAND (not armable), allowed in GUIDED on the ground; disarm on the ground
    assert gcs.set_mode(LAND) == ACCEPTED
    assert gcs.command(400, 1.0) == FAILED
    assert gcs.set_mode(GUIDED) == ACCEPTED
    assert gcs.command(400, 1.0) == ACCEPTED
    hb = gcs.wait_armed(True)
    assert hb.custom_mode == GUIDED and hb.system_status == 3 and not hb.base_mode & GUIDED_FLAG  # still landed
    assert gcs.command(400, 0.0) == ACCEPTED
    gcs.wait_armed(False)
    assert abs(gcs.local_position().z) < 0.05
    summary = _summary(proc, save)
    assert summary["personality"] == "ardupilot" and summary["copter_mode"] == "GUIDED"
    assert summary["ignored_setpoints"] == 1 and summary["final"]["armed"] is False
    assert summary["overruns"] == 0


@pytest.mark.sitl
@pytest.mark.slow
def test_disarm_delay_takeoff_guided_targets_timeout_and_land(ardupilot):
    gcs, proc, save = ardupilot
    assert gcs.command(511, 245.0, 100_000.0) == ACCEPTED  # EXTENDED_SYS_STATE at 10 Hz
    gcs.param_set("DISARM_DELAY", 2.0)
    gcs.param_set("GUID_TIMEOUT", 1.0)
    assert gcs.set_mode(GUIDED) == ACCEPTED
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, 1.5) == FAILED  # takeoff needs the vehicle armed
    # armed on the ground without a takeoff: disarmed after DISARM_DELAY
    assert gcs.command(400, 1.0) == ACCEPTED
    gcs.wait_armed(True)
    t_armed = time.monotonic()
    gcs.wait_armed(False, timeout_s=5.0)
    assert 1.5 <= time.monotonic() - t_armed <= 3.5
    gcs.param_set("DISARM_DELAY", 10.0)

    # a position target before lift-off ends the guided takeoff: the vehicle stays on the ground
    assert gcs.command(400, 1.0) == ACCEPTED
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, 1.5) == ACCEPTED
    gcs.position_target(POS_ONLY, 0.0, 0.0, -1.5)
    gcs.pump(1.5)
    assert abs(gcs.local_position().z) < 0.05
    assert gcs.latest["EXTENDED_SYS_STATE"].landed_state == ON_GROUND
    # a second takeoff, left alone: ON_GROUND -> TAKEOFF -> IN_AIR at 1.5 m above home
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, 1.5) == ACCEPTED
    gcs.landed_state(TAKEOFF_STATE, 3.0)
    gcs.landed_state(IN_AIR, 8.0)
    assert abs(gcs.local_position().z + 1.5) < 0.15
    hb = gcs.heartbeat()
    assert hb.base_mode & GUIDED_FLAG and hb.system_status == 4  # position control active, flying
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, 3.0) == FAILED  # already flying
    assert gcs.command(400, 0.0) == FAILED  # no disarm in the air without the force magic

    # guided position target (type_mask 3576): flies there and holds (position targets do not time out)
    gcs.position_target(POS_ONLY, 1.0, 2.0, -1.5)
    gcs.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and math.dist((m.x, m.y, m.z), (1.0, 2.0, -1.5)) < 0.15
             and math.hypot(m.vx, m.vy) < 0.1, 12.0, "at the position target")
    gcs.pump(1.5)  # beyond GUID_TIMEOUT: still there
    lp = gcs.local_position()
    assert math.dist((lp.x, lp.y, lp.z), (1.0, 2.0, -1.5)) < 0.15
    # velocity target (3527), then silence: GUID_TIMEOUT (1 s) stops the vehicle where it is
    for _ in range(10):
        gcs.position_target(VEL_ONLY, vx=0.0, vy=-0.6, vz=0.0)
        gcs.pump(0.1)
    moving = gcs.local_position()
    assert moving.vy < -0.3, moving
    gcs.pump(4.0)
    stopped = gcs.local_position()
    assert math.hypot(stopped.vx, stopped.vy) < 0.1, stopped
    assert 0.3 < 2.0 - stopped.y < 2.0, stopped  # moved west, then stopped within about a second's travel
    gcs.pump(1.0)
    assert abs(gcs.local_position().y - stopped.y) < 0.1

    # NAV_LAND: LAND mode, LANDING, on the ground, disarmed by the land detector
    assert gcs.command(21) == ACCEPTED
    gcs.wait_mode(LAND)
    gcs.landed_state(LANDING, 2.0)
    gcs.landed_state(ON_GROUND, 10.0)
    gcs.wait_armed(False, timeout_s=3.0)
    summary = _summary(proc, save)
    kinds = [e["event"] for e in summary["events"]]
    assert kinds.count("takeoff_interrupted") == 1 and "takeoff_complete" in kinds and "guided_timeout" in kinds
    reasons = [e.get("reason") for e in summary["events"] if e["event"] == "disarmed"]
    assert reasons == ["DISARM_DELAY", "landed"], reasons
    assert summary["final"]["landed_state"] == "ON_GROUND" and summary["copter_mode"] == "LAND"
    assert summary["overruns"] == 0


# ---------------------------------------------------------------------------- in-process (no sockets)
class _Offline:
    """The personality inside a MockAutopilot without a link: messages in through ``_handle``, output captured."""

    def __init__(self, faults: FaultConfig | None = None, **cfg) -> None:
        self.ap = MockAutopilot(AutopilotConfig(personality="ardupilot", listen_port=0, send_port=0, record=False,
                                                **cfg), faults)
        self.sent: list[tuple] = []
        self.ap._send = lambda name, *args: self.sent.append((name, *args))
        self.p = self.ap.personality
        self.mav = mavlink_dialect()

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.ap.dt_s))):
            self.ap._tick()

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.ap._handle(self.mav.MAVLink_command_long_message(1, 1, command, 0, *p))
        acks = [m for m in self.sent if m[0] == "command_ack" and m[1] == command]
        return int(acks[-1][2])

    def target(self, mask: int, *fields: float, frame: int = 1) -> None:
        f = list(fields) + [0.0] * (11 - len(fields))
        self.ap._handle(self.mav.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *f))

    def attitude(self, q, thrust: float, mask: int = 7) -> None:
        self.ap._handle(self.mav.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), 0.0, 0.0, 0.0, thrust))

    def fly_to_hover(self, alt_m: float = 1.0) -> None:
        assert self.command(176, 1.0, GUIDED) == ACCEPTED
        assert self.command(400, 1.0) == ACCEPTED
        assert self.command(22, 0, 0, 0, 0, 0, 0, alt_m) == ACCEPTED
        self.run(3.0)
        assert self.ap.landed_state.name == "IN_AIR"

    def events(self, kind: str) -> list[dict]:
        return [e for e in self.ap.events if e["event"] == kind]

    @property
    def pos(self) -> np.ndarray:
        return np.asarray(self.ap.plant.state.pos_enu_m)


def test_config_and_mode_names():
    assert copter_mode_number("guided") == 4 and copter_mode_number("OFFBOARD") == 4  # FlightMode name -> GUIDED
    assert copter_mode_number("HOLD") == 5 and copter_mode_number(17) == 17
    with pytest.raises(ValueError, match="copter mode"):
        copter_mode_number("WARP")
    with pytest.raises(ValueError, match="no ArduCopter mode number"):
        copter_mode_number(8)
    with pytest.raises(AutopilotConfigError, match="personality"):
        AutopilotConfig(personality="inav")
    with pytest.raises(AutopilotConfigError, match="not simulated"):
        MockAutopilot(AutopilotConfig(personality="ardupilot", initial_mode="AUTO", listen_port=0, send_port=0))
    assert _Offline(initial_mode="LOITER").p.mode_name == "LOITER"


def test_type_mask_groups_and_invalid_targets_follow_arducopter():
    o = _Offline()
    o.fly_to_hover()
    # a group with any ignore bit is ignored whole: x/y set but z ignored (and no velocity) -> invalid -> stop
    o.target(POS_ONLY | 4, 1.0, 0.0, -1.0)
    assert o.p.submode == "stop" and len(o.events("guided_stop")) == 1
    o.target(POS_ONLY & ~(64 | 128 | 256), 1.0, 0.0, -1.0, 0, 0, 0, 0.5, 0, 0)  # pos + acc, no velocity: invalid
    assert o.p.submode == "stop" and len(o.events("guided_stop")) == 2
    o.target(VEL_ONLY, 0, 0, 0, float("nan"), 0.0, 0.0)  # NaN velocity: rejected, stop
    assert len(o.events("guided_stop")) == 3 and any("vx/vy/vz" in k for k in o.ap.rejected)
    o.target(0xC00 | 512, 0, 0, -1, 0, 0, 0, 1.0, 0, 0)  # FORCE_SET with acceleration
    assert len(o.events("guided_stop")) == 4
    o.target(3520, 0.5, 0.0, -1.2, 0.1, 0.0, 0.0)  # pos + vel -> PosVelAccel
    assert o.p.submode == "posvelaccel"
    o.target(VEL_ONLY, 0, 0, 0, 0.3, 0.0, 0.0)
    assert o.p.submode == "velaccel"
    o.target(POS_ONLY, 0.5, -0.5, -1.2)
    assert o.p.submode == "pos"
    o.run(4.0)  # NED (0.5, -0.5, -1.2) = ENU (-0.5, 0.5, 1.2)
    np.testing.assert_allclose(o.pos, [-0.5, 0.5, 1.2], atol=0.1)
    o.target(POS_ONLY, 0.0, 0.0, -1.0, frame=8)  # BODY_NED: not simulated -> rejected, stop
    assert o.p.submode == "stop"


def test_attitude_target_climb_rate_and_timeout():
    o = _Offline()
    o.fly_to_hover()
    o.ap.params["GUID_TIMEOUT"] = 1.0
    level = frames.quat_enu_flu_to_ned_frd(o.ap.plant.state.quat_wxyz)  # level at the current heading
    z0 = o.pos[2]
    for _ in range(10):  # thrust 0.75 = climb at half WPNAV_SPEED_UP (1.25 m/s), 1 s
        o.attitude(level, 0.75)
        o.run(0.1)
    assert o.p.submode == "angle"
    climbed = o.pos[2] - z0
    assert 0.6 < climbed < 1.4, climbed
    o.run(3.0)  # no more targets: GUID_TIMEOUT levels the vehicle at zero climb rate
    assert [e["submode"] for e in o.events("guided_timeout")] == ["angle"]
    assert abs(o.ap.plant.state.vel_enu_mps[2]) < 0.15
    o.attitude(level, 0.5, mask=7 | 64)  # thrust ignored: invalid -> stop
    assert o.p.submode == "stop"


def test_pilot_mode_change_rtl_and_takeoff_rules():
    o = _Offline(FaultConfig(pilot_mode_change=(8.0, "RTL")))
    o.fly_to_hover(1.5)
    assert o.command(22, 0, 0, 0, 0, 0, 0, 3.0) == FAILED  # already flying
    o.target(POS_ONLY, 2.0, 1.0, -1.5)
    o.run(4.0)
    np.testing.assert_allclose(o.pos, [1.0, 2.0, 1.5], atol=0.15)
    assert o.ap.t_s < 8.0
    o.run(14.0)  # the pilot's RTL at t = 8 s: back over home, land, disarm
    assert [e["new"] for e in o.events("mode")][-1] == "RTL" and o.events("mode")[-1]["source"] == "pilot"
    assert not o.ap.armed and o.ap.landed_state.name == "ON_GROUND"
    np.testing.assert_allclose(o.pos[:2], [0.0, 0.0], atol=0.35)
    # takeoff only from a mode with a user takeoff; ALT_HOLD only without navigation (param3 != 0)
    assert o.command(176, 1.0, 2.0) == ACCEPTED and o.command(400, 1.0) == ACCEPTED
    assert o.command(22, 0, 0, 0, 0, 0, 0, 1.0) == FAILED
    assert o.command(22, 0, 0, 1, 0, 0, 0, 1.0) == ACCEPTED

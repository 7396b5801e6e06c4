"""flightstack.link.messages: validated decoding of real MAVLink 2 bytes, setpoint encoding both ways."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.link import frames
from flightstack.link import messages as msgs
from flightstack.link import profiles as pf
from flightstack.link.connection import mavlink_dialect
from flightstack.planners.base import TrajectorySetpoint

NAN = math.nan


class _Sink:
    def __init__(self):
        self.buf = b""

    def write(self, b):
        self.buf += bytes(b)


def _wire(name, *args):
    """Encode with pymavlink as system 1 / component 1, then parse the bytes back (real MAVLink 2 frames)."""
    m = mavlink_dialect()
    sink = _Sink()
    tx = m.MAVLink(sink, srcSystem=1, srcComponent=1)
    getattr(tx, f"{name}_send")(*args)
    assert sink.buf[0] == 0xFD  # MAVLink 2 magic
    rx = m.MAVLink(None)
    out = rx.parse_buffer(sink.buf)
    assert out and len(out) == 1
    return out[0]


def test_local_position_and_attitude_are_converted_to_enu_flu():
    dec = msgs.MessageDecoder()
    lp = dec.decode(_wire("local_position_ned", 1500, 2.0, 1.0, -3.0, 0.5, -0.25, -1.0))
    assert isinstance(lp, msgs.LocalPosition)
    assert lp.t_boot_s == 1.5
    np.testing.assert_allclose(lp.pos_enu_m, [1.0, 2.0, 3.0])  # east 1, north 2, up 3
    np.testing.assert_allclose(lp.vel_enu_mps, [-0.25, 0.5, 1.0])
    # NED identity attitude = level, nose north = ENU yaw +90 deg
    att = dec.decode(_wire("attitude_quaternion", 10, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0.0] * 4))
    assert abs(frames.yaw_from_quat(att.quat_wxyz) - math.pi / 2) < 1e-6
    np.testing.assert_allclose(att.omega_flu_radps, [0.1, -0.2, -0.3], rtol=1e-6)
    assert dec.accepted["LOCAL_POSITION_NED"] == 1 and dec.n_rejected == 0


def test_odometry_body_velocity_is_rotated_to_world():
    dec = msgs.MessageDecoder()
    yaw_ned = math.pi / 2  # nose east
    q = [math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2)]
    cov = [NAN] + [0.0] * 20
    od = dec.decode(_wire("odometry", 1_000_000, 1, 12, 1.0, 2.0, -3.0, q, 2.0, 0.0, 0.0, 0.0, 0.0, 0.5, cov, cov,
                          0, 0, 100))
    assert isinstance(od, msgs.Odometry)
    np.testing.assert_allclose(od.pos_enu_m, [2.0, 1.0, 3.0])
    np.testing.assert_allclose(od.vel_enu_mps, [2.0, 0.0, 0.0], atol=1e-6)  # forward 2 m/s, nose east -> east
    np.testing.assert_allclose(od.omega_flu_radps, [0.0, 0.0, -0.5], atol=1e-7)
    assert abs(frames.yaw_from_quat(od.quat_wxyz)) < 1e-6
    # unsupported frame is rejected and counted
    assert dec.decode(_wire("odometry", 1, 8, 12, 0, 0, 0, q, 0, 0, 0, 0, 0, 0, cov, cov, 0, 0, 0)) is None
    assert dec.rejected["ODOMETRY: ODOMETRY.frame_id"] == 1


@pytest.mark.parametrize(
    ("name", "args", "reason"),
    [
        ("local_position_ned", (0, NAN, 0.0, 0.0, 0.0, 0.0, 0.0), "LOCAL_POSITION_NED.x/y/z"),
        ("local_position_ned", (0, 0.0, 0.0, 0.0, 1e4, 0.0, 0.0), "LOCAL_POSITION_NED.vx/vy/vz"),
        ("attitude_quaternion", (0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4), "ATTITUDE_QUATERNION.q1..q4"),
        ("attitude_quaternion", (0, 1.0, 0.0, 0.0, 0.0, math.inf, 0.0, 0.0, [0.0] * 4), "ATTITUDE_QUATERNION.rates"),
        ("extended_sys_state", (0, 9), "EXTENDED_SYS_STATE.landed_state"),
        ("home_position", (int(95e7), 0, 0, 0.0, 0.0, 0.0, [1.0, 0, 0, 0], 0.0, 0.0, 0.0, 0), "HOME_POSITION"),
    ],
)
def test_bad_content_is_rejected_and_counted(name, args, reason):
    dec = msgs.MessageDecoder()
    assert dec.decode(_wire(name, *args)) is None
    assert dec.n_rejected == 1
    (key,) = dec.rejected
    assert key.split(": ", 1)[1].startswith(reason)


def test_heartbeat_ack_timesync_home_sysstatus():
    dec = msgs.MessageDecoder()
    hb = dec.decode(_wire("heartbeat", 2, 12, 1 | 128, pf.px4_custom_mode(6), 4, 3))
    assert hb.armed and hb.autopilot == 12 and hb.system_id == 1 and hb.component_id == 1
    assert pf.PX4Profile().decode_mode(hb.custom_mode, hb.base_mode) == pf.FlightMode.OFFBOARD
    ack = dec.decode(_wire("command_ack", 400, 2, 0, 0, 1, 191))
    assert (ack.command, ack.result, ack.target_component) == (400, 2, 191)
    ts = dec.decode(_wire("timesync", 0, 123456789))
    assert ts == msgs.Timesync(0, 123456789)
    home = dec.decode(_wire("home_position", int(47.3977420 * 1e7), int(8.5455940 * 1e7), 488000, 2.0, 1.0, -0.5,
                            [1.0, 0, 0, 0], 0.0, 0.0, 0.0, 0))
    assert home.latitude_deg == pytest.approx(47.397742) and home.altitude_amsl_m == pytest.approx(488.0)
    np.testing.assert_allclose(home.pos_enu_m, [1.0, 2.0, 0.5])
    ss = dec.decode(_wire("sys_status", 0, 0, 0, 250, 65535, -1, -1, 0, 0, 0, 0, 0, 0))
    assert math.isnan(ss.battery_voltage_v) and math.isnan(ss.battery_remaining_pct)
    assert dec.decode(_wire("vfr_hud", 0.0, 0.0, 0, 0, 0.0, 0.0)) is None
    assert dec.ignored["VFR_HUD"] == 1


def _sp_wire(t: msgs.PositionTargetNed):
    return _wire("set_position_target_local_ned", 0, 1, 1, t.coordinate_frame, t.type_mask, t.x, t.y, t.z, t.vx, t.vy,
                 t.vz, t.afx, t.afy, t.afz, t.yaw, t.yaw_rate)


def test_setpoint_encoding_known_values():
    sp = TrajectorySetpoint(pos_enu_m=(1.0, 2.0, 3.0), yaw_rad=0.0)
    t = msgs.position_target_from_setpoint(sp)
    assert (t.x, t.y, t.z) == (2.0, 1.0, -3.0)
    assert t.yaw == pytest.approx(math.pi / 2)  # ENU yaw 0 (east) = NED yaw +90 deg
    assert t.type_mask == pf.position_type_mask(True, False, False, True, False)
    # velocity-only with altitude hold, per axis
    sp = TrajectorySetpoint(pos_enu_m=(NAN, NAN, 2.0), vel_enu_mps=(1.0, -1.0, NAN), yaw_rate_radps=0.2)
    t = msgs.position_target_from_setpoint(sp)
    assert t.type_mask == (pf.TYPE_MASK_X_IGNORE | pf.TYPE_MASK_Y_IGNORE | pf.TYPE_MASK_VZ_IGNORE
                           | pf.TYPE_MASK_ACCELERATION_IGNORE | pf.TYPE_MASK_YAW_IGNORE)
    assert (t.vx, t.vy, t.z, t.yaw_rate) == (-1.0, 1.0, -2.0, pytest.approx(-0.2))
    with pytest.raises(msgs.MessageRejectedError, match="no position"):
        msgs.position_target_from_setpoint(TrajectorySetpoint(yaw_rad=1.0))
    with pytest.raises(msgs.MessageRejectedError, match="pos_enu_m"):
        msgs.position_target_from_setpoint(TrajectorySetpoint(pos_enu_m=(math.inf, 0.0, 1.0)))


maybe = st.one_of(st.just(NAN), st.floats(-500, 500, allow_nan=False))
vec = st.tuples(maybe, maybe, maybe)
maybe_small = st.one_of(st.just(NAN), st.floats(-100, 100, allow_nan=False))
vec_small = st.tuples(maybe_small, maybe_small, maybe_small)


@settings(max_examples=60, deadline=None)
@given(vec, vec_small, vec_small, st.one_of(st.just(NAN), st.floats(-3.1, 3.1)),
       st.one_of(st.just(NAN), st.floats(-3, 3)))
def test_setpoint_round_trip_over_the_wire(pos, vel, acc, yaw, rate):
    sp = TrajectorySetpoint(pos_enu_m=pos, vel_enu_mps=vel, acc_enu_mps2=acc, yaw_rad=yaw, yaw_rate_radps=rate)
    if all(math.isnan(v) for v in pos + vel + acc):
        with pytest.raises(msgs.MessageRejectedError):
            msgs.position_target_from_setpoint(sp)
        return
    back = msgs.setpoint_from_position_target(_sp_wire(msgs.position_target_from_setpoint(sp)))
    for a, b in ((sp.pos_enu_m, back.pos_enu_m), (sp.vel_enu_mps, back.vel_enu_mps),
                 (sp.acc_enu_mps2, back.acc_enu_mps2)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-6, atol=1e-4)  # float32 on the wire
    for a, b in ((sp.yaw_rad, back.yaw_rad), (sp.yaw_rate_radps, back.yaw_rate_radps)):
        assert math.isnan(a) == math.isnan(b)
        if not math.isnan(a):
            assert abs(frames.wrap_pi(a - b)) < 1e-5


def test_incoming_setpoint_validation():
    base = dict(coordinate_frame=1, x=0.0, y=0.0, z=-1.0, vx=0.0, vy=0.0, vz=0.0, afx=0.0, afy=0.0, afz=0.0,
                yaw=0.0, yaw_rate=0.0)
    pos_only = pf.position_type_mask(True, False, False, True, False)
    ok = msgs.setpoint_from_position_target(msgs.PositionTargetNed(type_mask=pos_only, **base))
    assert ok.pos_enu_m == (0.0, 0.0, 1.0) and math.isnan(ok.vel_enu_mps[0])
    bad = [
        (dict(base, coordinate_frame=8), pos_only, "coordinate_frame"),
        (base, pos_only | pf.TYPE_MASK_FORCE_SET, "type_mask"),
        (base, 0x1FF, "type_mask"),
        (dict(base, z=math.inf), pos_only, "x/y/z"),
        (dict(base, x=1e7), pos_only, "x/y/z"),
    ]
    for fields, mask, reason in bad:
        with pytest.raises(msgs.MessageRejectedError, match=reason):
            msgs.setpoint_from_position_target(msgs.PositionTargetNed(type_mask=mask, **fields))
    # NaN in a used field means "not set" (PX4 reads it so) unless everything is NaN
    sp = msgs.setpoint_from_position_target(msgs.PositionTargetNed(type_mask=pos_only, **dict(base, x=NAN)))
    assert math.isnan(sp.pos_enu_m[1]) and sp.pos_enu_m[2] == 1.0


def test_attitude_target_round_trip():
    q_enu = frames.quat_from_euler_zyx(0.1, -0.2, 0.7)
    f = msgs.attitude_target_fields(q_enu, 0.6, omega_flu_radps=(0.1, 0.2, 0.3))
    m = _wire("set_attitude_target", 0, 1, 1, f["type_mask"], f["q"], f["body_roll_rate"], f["body_pitch_rate"],
              f["body_yaw_rate"], f["thrust"])
    att = msgs.attitude_setpoint_from_target(m)
    assert abs(abs(float(np.dot(att.quat_wxyz, q_enu))) - 1.0) < 1e-6
    np.testing.assert_allclose(att.omega_flu_radps, [0.1, 0.2, 0.3], rtol=1e-6)
    assert att.thrust == pytest.approx(0.6)
    f2 = msgs.attitude_target_fields(q_enu, 0.5)
    assert f2["type_mask"] == pf.ATT_MASK_RATES_IGNORE
    assert np.isnan(msgs.attitude_setpoint_from_target(_wire(
        "set_attitude_target", 0, 1, 1, f2["type_mask"], f2["q"], 0.0, 0.0, 0.0, 0.5)).omega_flu_radps).all()
    with pytest.raises(msgs.MessageRejectedError, match="thrust"):
        msgs.attitude_target_fields(q_enu, 1.5)
    with pytest.raises(msgs.MessageRejectedError, match="q"):
        msgs.attitude_setpoint_from_target(_wire("set_attitude_target", 0, 1, 1, 0, [0.1, 0, 0, 0], 0, 0, 0, 0.5))

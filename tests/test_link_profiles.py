"""flightstack.link.profiles: PX4 / ArduPilot mode encodings and type masks."""

from __future__ import annotations

import math

import pytest

from flightstack.link import profiles as pf
from flightstack.link.connection import mavlink_dialect

FM = pf.FlightMode


def test_px4_custom_mode_packing_matches_px4():
    # px4_custom_mode union: reserved uint16, main_mode uint8, sub_mode uint8 (little endian uint32)
    assert pf.px4_custom_mode(6) == 6 << 16 == 393216  # OFFBOARD
    assert pf.px4_custom_mode(4, 3) == (4 << 16) | (3 << 24) == 50593792  # AUTO.LOITER
    p = pf.PX4Profile()
    assert p.custom_mode(FM.OFFBOARD) == 393216
    assert p.custom_mode(FM.POSCTL) == 3 << 16
    assert p.custom_mode(FM.LAND) == (4 << 16) | (6 << 24)
    assert p.custom_mode(FM.TAKEOFF) == (4 << 16) | (2 << 24)
    for mode in p.MODES:
        assert p.decode_mode(p.custom_mode(mode)) == mode
    assert p.decode_mode(p.custom_mode(FM.OFFBOARD), base_mode=0) == FM.UNKNOWN  # custom flag missing
    assert p.decode_mode(pf.px4_custom_mode(9)) == FM.UNKNOWN
    # a non-AUTO main mode ignores the sub mode byte
    assert p.decode_mode(pf.px4_custom_mode(6, 7)) == FM.OFFBOARD
    assert pf.px4_unpack_custom_mode(p.custom_mode(FM.HOLD)) == (4, 3)


def test_px4_set_mode_and_takeoff_params():
    p = pf.PX4Profile()
    cmd = p.set_mode_command(FM.HOLD)
    assert cmd.command == 176 and cmd.params[:3] == (1.0, 4.0, 3.0)
    assert p.set_mode_command(FM.OFFBOARD).params[:3] == (1.0, 6.0, 0.0)
    params = p.takeoff_params(2.5, 488.0)
    assert params[6] == pytest.approx(490.5)
    assert math.isnan(p.takeoff_params(2.5, None)[6])
    with pytest.raises(pf.ModeError, match="BRAKE"):
        p.custom_mode(FM.BRAKE)


def test_ardupilot_copter_modes():
    a = pf.ArduCopterProfile()
    assert a.custom_mode(FM.OFFBOARD) == 4  # GUIDED
    assert a.custom_mode(FM.LAND) == 9
    assert a.custom_mode(FM.HOLD) == 5  # LOITER
    assert a.custom_mode(FM.RTL) == 6
    assert a.decode_mode(17) == FM.BRAKE
    assert a.decode_mode(99) == FM.UNKNOWN
    assert a.set_mode_command(FM.OFFBOARD).params[:2] == (1.0, 4.0)
    assert a.takeoff_params(3.0, 500.0)[6] == 3.0  # relative altitude
    assert not a.needs_setpoint_stream_before_offboard
    with pytest.raises(pf.ModeError, match="TAKEOFF"):
        a.custom_mode(FM.TAKEOFF)


def test_profile_for():
    assert isinstance(pf.profile_for(12), pf.PX4Profile)
    assert isinstance(pf.profile_for("ardupilot"), pf.ArduCopterProfile)
    assert isinstance(pf.profile_for(3), pf.ArduCopterProfile)
    with pytest.raises(pf.ModeError, match="unknown"):
        pf.profile_for("betaflight")


def test_type_mask_constants_match_pymavlink():
    m = mavlink_dialect()
    assert pf.TYPE_MASK_X_IGNORE == m.POSITION_TARGET_TYPEMASK_X_IGNORE
    assert pf.TYPE_MASK_AZ_IGNORE == m.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    assert pf.TYPE_MASK_FORCE_SET == m.POSITION_TARGET_TYPEMASK_FORCE_SET
    assert pf.TYPE_MASK_YAW_IGNORE == m.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    assert pf.TYPE_MASK_YAW_RATE_IGNORE == m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert pf.ATT_MASK_ATTITUDE_IGNORE == m.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    assert pf.ATT_MASK_THROTTLE_IGNORE == m.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    assert pf.MAV_AUTOPILOT_PX4 == m.MAV_AUTOPILOT_PX4
    assert pf.MAV_MODE_FLAG_SAFETY_ARMED == m.MAV_MODE_FLAG_SAFETY_ARMED
    assert pf.LandedState.IN_AIR == m.MAV_LANDED_STATE_IN_AIR


def test_position_type_mask():
    # position only (PX4's usual "position setpoint"): velocity, acceleration and yaw rate ignored
    mask = pf.position_type_mask(True, False, False, True, False)
    assert mask == 8 | 16 | 32 | 64 | 128 | 256 | 2048 == 0b1001_1111_1000
    # velocity only with yaw rate
    assert pf.position_type_mask(False, True, False, False, True) == 1 | 2 | 4 | 64 | 128 | 256 | 1024
    # per axis: x, y velocity + z position
    assert pf.position_type_mask((False, False, True), (True, True, False), False, True, False) == (
        1 | 2 | 32 | 64 | 128 | 256 | 2048)
    assert pf.position_type_mask(True, True, True, True, True) == 0

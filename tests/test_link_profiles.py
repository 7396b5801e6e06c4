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
    m = mavlink_dialect()  # the dialect on the wire (MAVLink 2)
    for short, full in (("X_IGNORE", "X_IGNORE"), ("AZ_IGNORE", "AZ_IGNORE"), ("FORCE_SET", "FORCE_SET"),
                        ("YAW_IGNORE", "YAW_IGNORE"), ("YAW_RATE_IGNORE", "YAW_RATE_IGNORE")):
        assert getattr(pf, "TYPE_MASK_" + short) == getattr(m, "POSITION_TARGET_TYPEMASK_" + full)
    assert pf.ATT_MASK_ATTITUDE_IGNORE == m.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    assert pf.ATT_MASK_THROTTLE_IGNORE == m.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    assert pf.ATT_MASK_RATES_IGNORE == 1 | 2 | 4
    # not in every pymavlink release's enum (common.xml: bit 5 = thrust_body set); equal where defined
    assert pf.ATT_MASK_THRUST_BODY_SET == getattr(m, "ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET", 32) == 32
    assert {s.name: int(s) for s in pf.LandedState} == {
        n: getattr(m, "MAV_LANDED_STATE_" + n) for n in ("UNDEFINED", "ON_GROUND", "IN_AIR", "TAKEOFF", "LANDING")}


def test_values_used_equal_pymavlink_and_px4_ardupilot_definitions():
    """The wire dialect agrees with the modules the code takes its constants from, and the mode tables agree
    with pymavlink's own PX4 (mavutil.px4_map) and ArduCopter (mavutil.mode_mapping_acm) tables."""
    from pymavlink.dialects.v20 import ardupilotmega, common

    from flightstack.link.commander import FORCE_DISARM_MAGIC, MavResult

    m = mavlink_dialect()
    for name in ("MAV_CMD_NAV_LAND", "MAV_CMD_NAV_TAKEOFF", "MAV_CMD_DO_SET_MODE", "MAV_CMD_COMPONENT_ARM_DISARM",
                 "MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_REQUEST_MESSAGE", "MAV_AUTOPILOT_PX4",
                 "MAV_AUTOPILOT_ARDUPILOTMEGA", "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED", "MAV_MODE_FLAG_SAFETY_ARMED",
                 "MAV_FRAME_LOCAL_NED", "MAV_FRAME_BODY_FRD", "MAV_TYPE_ONBOARD_CONTROLLER", "MAV_STATE_ACTIVE"):
        assert getattr(common, name) == getattr(m, name), name
    for r in MavResult:  # CANCELLED (6) is missing from older pymavlink enums: equal where defined
        assert r == getattr(common, "MAV_RESULT_" + r.name, r), r
    assert FORCE_DISARM_MAGIC == 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 (no pymavlink name)
    px4 = pf.PX4Profile()
    for name, (_base, main, sub) in pf.mavutil.px4_map.items():
        mode = {"LOITER": FM.HOLD}.get(name, getattr(FM, name, None))
        if mode is not None and mode in px4.MODES:
            assert px4.main_sub(mode) == (main, sub), name
    assert px4.main_sub(FM.OFFBOARD) == (pf.mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0) == (6, 0)
    apm = pf.ArduCopterProfile()
    by_name = {v: k for k, v in pf.mavutil.mode_mapping_acm.items()}
    copter_names = {FM.STABILIZED: "STABILIZE", FM.ACRO: "ACRO", FM.ALTCTL: "ALT_HOLD", FM.MISSION: "AUTO",
                    FM.OFFBOARD: "GUIDED", FM.HOLD: "LOITER", FM.RTL: "RTL", FM.LAND: "LAND", FM.POSCTL: "POSHOLD",
                    FM.BRAKE: "BRAKE"}
    assert {mode: by_name[copter_names[mode]] for mode in apm.MODES} == apm.MODES
    assert apm.custom_mode(FM.OFFBOARD) == ardupilotmega.COPTER_MODE_GUIDED == 4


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

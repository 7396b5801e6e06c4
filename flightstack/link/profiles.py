"""Autopilot personalities: how PX4 and ArduPilot copter encode flight modes and accept commands.

PX4 packs ``custom_mode`` as ``main_mode << 16 | sub_mode << 24`` (``px4_custom_mode`` union: two
reserved bytes, then main mode, then sub mode). ArduPilot uses the copter mode number directly.
Offboard control is ``OFFBOARD`` on PX4 (main mode 6) and ``GUIDED`` (4) on ArduPilot.

Protocol differences the commander acts on: ``setpoints_end_takeoff`` (ArduCopter: a position/attitude target
sent during a MAV_CMD_NAV_TAKEOFF ends it, and before lift-off leaves the vehicle on the ground) and
``stream_requests`` (ArduPilot streams groups at its SRx_ rates, EXTENDED_SYS_STATE in none of them: the
commander asks for the messages it needs with MAV_CMD_SET_MESSAGE_INTERVAL).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega  # ArduCopter's mode numbers (COPTER_MODE_*)
from pymavlink.dialects.v20 import common as mavlink  # common.xml's enums (MAV_*, POSITION_TARGET_TYPEMASK_*, ...)

from flightstack.link.connection import mavutil_module

mavutil = mavutil_module()  # (MAVLink 2) PX4's custom main/sub modes: PX4_CUSTOM_MAIN_MODE_*, PX4_CUSTOM_SUB_MODE_*

# POSITION_TARGET_TYPEMASK bits (a set bit means "ignore this field"), short names
TYPE_MASK_X_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
TYPE_MASK_Y_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
TYPE_MASK_Z_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
TYPE_MASK_VX_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
TYPE_MASK_VY_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
TYPE_MASK_VZ_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
TYPE_MASK_AX_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
TYPE_MASK_AY_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
TYPE_MASK_AZ_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
TYPE_MASK_FORCE_SET = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
TYPE_MASK_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
TYPE_MASK_YAW_RATE_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
TYPE_MASK_POSITION_IGNORE = TYPE_MASK_X_IGNORE | TYPE_MASK_Y_IGNORE | TYPE_MASK_Z_IGNORE
TYPE_MASK_VELOCITY_IGNORE = TYPE_MASK_VX_IGNORE | TYPE_MASK_VY_IGNORE | TYPE_MASK_VZ_IGNORE
TYPE_MASK_ACCELERATION_IGNORE = TYPE_MASK_AX_IGNORE | TYPE_MASK_AY_IGNORE | TYPE_MASK_AZ_IGNORE
TYPE_MASK_ALL_IGNORE = 0xFFF & ~TYPE_MASK_FORCE_SET

# ATTITUDE_TARGET_TYPEMASK bits, short names
ATT_MASK_BODY_ROLL_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
ATT_MASK_BODY_PITCH_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
ATT_MASK_BODY_YAW_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
# bit 5 (thrust_body set): in common.xml since 2021, not in pymavlink 2.4.50's enum
ATT_MASK_THRUST_BODY_SET = getattr(mavlink, "ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET", 32)
ATT_MASK_THROTTLE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
ATT_MASK_ATTITUDE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
ATT_MASK_RATES_IGNORE = ATT_MASK_BODY_ROLL_RATE_IGNORE | ATT_MASK_BODY_PITCH_RATE_IGNORE | ATT_MASK_BODY_YAW_RATE_IGNORE


class FlightMode(enum.Enum):
    """Autopilot-independent flight modes (MAVSDK-like names)."""

    UNKNOWN = "unknown"
    MANUAL = "manual"
    STABILIZED = "stabilized"
    ACRO = "acro"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    OFFBOARD = "offboard"
    HOLD = "hold"  # PX4 AUTO.LOITER, ArduPilot LOITER
    TAKEOFF = "takeoff"
    LAND = "land"
    RTL = "rtl"
    MISSION = "mission"
    READY = "ready"
    BRAKE = "brake"


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class ModeError(ValueError):
    """A flight mode this autopilot cannot be put in, or a custom mode it does not define."""


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """Pack PX4 (main, sub) into the HEARTBEAT ``custom_mode`` uint32."""
    if not (0 <= main_mode <= 255 and 0 <= sub_mode <= 255):
        raise ModeError(f"px4 mode: main/sub must be 0..255, got main={main_mode} sub={sub_mode}")
    return (main_mode << 16) | (sub_mode << 24)


def px4_unpack_custom_mode(custom_mode: int) -> tuple[int, int]:
    """HEARTBEAT ``custom_mode`` -> PX4 (main, sub)."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


@dataclass(frozen=True)
class SetModeCommand:
    """A MAV_CMD_DO_SET_MODE (176) command: params 1..7."""

    params: tuple[float, float, float, float, float, float, float]
    command: int = mavlink.MAV_CMD_DO_SET_MODE


class AutopilotProfile:
    """Base class; see :class:`PX4Profile` and :class:`ArduCopterProfile`."""

    name = "generic"
    mav_autopilot = mavlink.MAV_AUTOPILOT_GENERIC
    offboard_mode = FlightMode.OFFBOARD
    needs_setpoint_stream_before_offboard = True
    # True: a position/attitude target sent while a commanded takeoff is still running ends that takeoff
    # (ArduCopter leaves GUIDED's TakeOff sub mode; before lift-off the vehicle then stays on the ground)
    setpoints_end_takeoff = False
    # (message name, rate Hz) the commander asks for with MAV_CMD_SET_MESSAGE_INTERVAL while they do not arrive
    stream_requests: tuple[tuple[str, float], ...] = ()

    def custom_mode(self, mode: FlightMode) -> int:
        raise NotImplementedError

    def decode_mode(self, custom_mode: int, base_mode: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) -> FlightMode:
        raise NotImplementedError

    def set_mode_command(self, mode: FlightMode) -> SetModeCommand:
        raise NotImplementedError

    def takeoff_params(self, altitude_rel_m: float, home_amsl_m: float | None) -> tuple[float, ...]:
        """MAV_CMD_NAV_TAKEOFF (22) params 1..7."""
        raise NotImplementedError


class PX4Profile(AutopilotProfile):
    name = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    offboard_mode = FlightMode.OFFBOARD
    needs_setpoint_stream_before_offboard = True

    MODES: dict[FlightMode, tuple[int, int]] = {
        FlightMode.MANUAL: (mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL, 0),
        FlightMode.ALTCTL: (mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL, 0),
        FlightMode.POSCTL: (mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL, 0),
        FlightMode.ACRO: (mavutil.PX4_CUSTOM_MAIN_MODE_ACRO, 0),
        FlightMode.OFFBOARD: (mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0),
        FlightMode.STABILIZED: (mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED, 0),
        FlightMode.READY: (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY),
        FlightMode.TAKEOFF: (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF),
        FlightMode.HOLD: (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER),
        FlightMode.MISSION: (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION),
        FlightMode.RTL: (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL),
        FlightMode.LAND: (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND),
    }
    _BY_CODE = {v: k for k, v in MODES.items()}

    def main_sub(self, mode: FlightMode) -> tuple[int, int]:
        try:
            return self.MODES[mode]
        except KeyError:
            raise ModeError(f"px4: flight mode {mode.name} has no PX4 custom mode") from None

    def custom_mode(self, mode: FlightMode) -> int:
        return px4_custom_mode(*self.main_sub(mode))

    def decode_mode(self, custom_mode: int, base_mode: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) -> FlightMode:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return FlightMode.UNKNOWN
        main, sub = px4_unpack_custom_mode(custom_mode)
        if main != mavutil.PX4_CUSTOM_MAIN_MODE_AUTO:
            sub = 0
        return self._BY_CODE.get((main, sub), FlightMode.UNKNOWN)

    def set_mode_command(self, mode: FlightMode) -> SetModeCommand:
        main, sub = self.main_sub(mode)
        return SetModeCommand((float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub),
                               0.0, 0.0, 0.0, 0.0))

    def takeoff_params(self, altitude_rel_m: float, home_amsl_m: float | None) -> tuple[float, ...]:
        # PX4: param7 is the AMSL altitude; NaN = use MIS_TAKEOFF_ALT. Lat/lon NaN = current position.
        alt = math.nan if home_amsl_m is None else float(home_amsl_m) + float(altitude_rel_m)
        return (-1.0, 0.0, 0.0, math.nan, math.nan, math.nan, alt)


class ArduCopterProfile(AutopilotProfile):
    name = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    offboard_mode = FlightMode.OFFBOARD  # maps to GUIDED
    needs_setpoint_stream_before_offboard = False
    setpoints_end_takeoff = True  # ModeGuided::set_destination* switch the sub mode away from TakeOff
    # ArduPilot streams message groups at its SRx_ rates (set on the vehicle, often 0 on companion ports):
    # ask for what the onboard process needs; EXTENDED_SYS_STATE (landed state) is in no group at all.
    stream_requests = (("LOCAL_POSITION_NED", 30.0), ("ATTITUDE", 30.0), ("EXTENDED_SYS_STATE", 5.0),
                       ("SYS_STATUS", 2.0))

    MODES: dict[FlightMode, int] = {
        FlightMode.STABILIZED: ardupilotmega.COPTER_MODE_STABILIZE,
        FlightMode.ACRO: ardupilotmega.COPTER_MODE_ACRO,
        FlightMode.ALTCTL: ardupilotmega.COPTER_MODE_ALT_HOLD,
        FlightMode.MISSION: ardupilotmega.COPTER_MODE_AUTO,
        FlightMode.OFFBOARD: ardupilotmega.COPTER_MODE_GUIDED,
        FlightMode.HOLD: ardupilotmega.COPTER_MODE_LOITER,
        FlightMode.RTL: ardupilotmega.COPTER_MODE_RTL,
        FlightMode.LAND: ardupilotmega.COPTER_MODE_LAND,
        FlightMode.POSCTL: ardupilotmega.COPTER_MODE_POSHOLD,
        FlightMode.BRAKE: ardupilotmega.COPTER_MODE_BRAKE,
    }
    _BY_CODE = {v: k for k, v in MODES.items()}

    def custom_mode(self, mode: FlightMode) -> int:
        try:
            return self.MODES[mode]
        except KeyError:
            raise ModeError(f"ardupilot: flight mode {mode.name} has no copter mode number") from None

    def decode_mode(self, custom_mode: int, base_mode: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) -> FlightMode:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:  # ArduPilot always sets it
            return FlightMode.UNKNOWN
        return self._BY_CODE.get(int(custom_mode), FlightMode.UNKNOWN)

    def set_mode_command(self, mode: FlightMode) -> SetModeCommand:
        return SetModeCommand((float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.custom_mode(mode)),
                               0.0, 0.0, 0.0, 0.0, 0.0))

    def takeoff_params(self, altitude_rel_m: float, home_amsl_m: float | None) -> tuple[float, ...]:
        # ArduCopter (GUIDED): param7 is the altitude above home.
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(altitude_rel_m))


def profile_for(name_or_autopilot: str | int) -> AutopilotProfile:
    """``"px4"`` / ``"ardupilot"`` or a HEARTBEAT ``autopilot`` field value -> profile."""
    key = name_or_autopilot
    if key in ("px4", mavlink.MAV_AUTOPILOT_PX4):
        return PX4Profile()
    if key in ("ardupilot", "apm", "arducopter", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA):
        return ArduCopterProfile()
    raise ModeError(f"autopilot profile: unknown {key!r}; expected 'px4', 'ardupilot' or MAV_AUTOPILOT 12 / 3")


def position_type_mask(pos_set: tuple[bool, bool, bool] | bool, vel_set: tuple[bool, bool, bool] | bool,
                       acc_set: tuple[bool, bool, bool] | bool, yaw_set: bool, yaw_rate_set: bool) -> int:
    """SET_POSITION_TARGET_LOCAL_NED ``type_mask`` (set bit = ignore) from which fields are given.

    Per-axis flags are (x, y, z) in the *NED* field order (x north, y east, z down)."""

    def axes(flag, bits):
        flags = (flag,) * 3 if isinstance(flag, bool) else tuple(bool(f) for f in flag)
        return sum(b for f, b in zip(flags, bits, strict=True) if not f)

    mask = axes(pos_set, (TYPE_MASK_X_IGNORE, TYPE_MASK_Y_IGNORE, TYPE_MASK_Z_IGNORE))
    mask |= axes(vel_set, (TYPE_MASK_VX_IGNORE, TYPE_MASK_VY_IGNORE, TYPE_MASK_VZ_IGNORE))
    mask |= axes(acc_set, (TYPE_MASK_AX_IGNORE, TYPE_MASK_AY_IGNORE, TYPE_MASK_AZ_IGNORE))
    if not yaw_set:
        mask |= TYPE_MASK_YAW_IGNORE
    if not yaw_rate_set:
        mask |= TYPE_MASK_YAW_RATE_IGNORE
    return mask

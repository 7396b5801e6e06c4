"""ArduCopter's numbers for the mock autopilot: mode numbers and the mode sets the personality uses, stream
groups and rates, parameters, capabilities (:mod:`sim.autopilot_ardupilot`)."""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import profiles as pf

FM = pf.FlightMode

# ArduCopter/mode.h Mode::Number, from pymavlink's ardupilotmega COPTER_MODE enum: name -> number
COPTER_MODES: dict[str, int] = {e.name.removeprefix("COPTER_MODE_"): number for number, e in
                                sorted(ardupilotmega.enums["COPTER_MODE"].items())
                                if not e.name.endswith("_ENUM_END")}
MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}
STABILIZE, ACRO, ALT_HOLD, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE = (
    COPTER_MODES[n] for n in ("STABILIZE", "ACRO", "ALT_HOLD", "GUIDED", "LOITER", "RTL", "LAND", "POSHOLD", "BRAKE"))
SIMULATED_MODES = frozenset({STABILIZE, ACRO, ALT_HOLD, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE})
ARMABLE_MODES = frozenset({STABILIZE, ACRO, ALT_HOLD, GUIDED, LOITER, POSHOLD})  # Mode::allows_arming (GCS)
POSITION_MODES = frozenset({GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE})  # horizontal position controller runs
USER_TAKEOFF_NAV = frozenset({GUIDED, LOITER, POSHOLD})  # has_user_takeoff(must_navigate=True)

LAND_DETECTOR_TRIGGER_S = 1.0
# AUTOPILOT_VERSION capabilities (GCS_MAVLINK_Copter::capabilities; distinct bits, so the sum is their OR)
_CAP = "MAV_PROTOCOL_CAPABILITY_"
CAPABILITIES = sum(getattr(mavlink, _CAP + c) for c in (
    "MISSION_FLOAT", "PARAM_FLOAT", "MISSION_INT", "COMMAND_INT", "SET_ATTITUDE_TARGET",
    "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "FLIGHT_TERMINATION", "MAVLINK2"))
ARDUCOPTER_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255  # 4.5.7 official

# MAV_DATA_STREAM id -> (SRx_ parameter suffix, messages of that group we simulate)
STREAM_GROUPS: dict[int, tuple[str, tuple[str, ...]]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("EXT_STAT", ("SYS_STATUS",)),
    mavlink.MAV_DATA_STREAM_POSITION: ("POSITION", ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("EXTRA1", ("ATTITUDE",)),
}
DEFAULT_STREAM_RATES_HZ = {"EXT_STAT": 2.0, "POSITION": 10.0, "EXTRA1": 10.0}
INTERVAL_MESSAGES = ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION", "SYS_STATUS",
                     "EXTENDED_SYS_STATE", "HOME_POSITION", "POSITION_TARGET_LOCAL_NED")

# ArduCopter parameters (ArduPilot units: cm/s for speeds); PARAM_SET changes them at run time
DEFAULT_PARAMS: dict[str, float] = {
    "DISARM_DELAY": 10.0,  # s, auto disarm when landed and throttle low
    "GUID_TIMEOUT": 3.0,  # s, guided velocity/acceleration/angle target timeout
    "GUID_OPTIONS": 0.0,  # bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, not climb rate
    "WPNAV_SPEED_UP": 250.0,  # cm/s
    "WPNAV_SPEED_DN": 150.0,  # cm/s
    "LAND_SPEED": 50.0,  # cm/s, final descent
    "MOT_SPOOL_TIME": 0.5,  # s
    "MOT_THST_HOVER": 0.35,  # hover thrust (0..1)
    "FS_GCS_ENABLE": 0.0,  # GCS failsafe off (not simulated)
}


def copter_mode_number(name_or_number: str | int) -> int:
    """``"GUIDED"`` / ``"guided"`` / ``4`` / a :class:`FlightMode` name (``"OFFBOARD"`` = GUIDED) -> mode number.

    Raises ValueError naming the value when it is no ArduCopter mode."""
    if isinstance(name_or_number, int) and not isinstance(name_or_number, bool):
        if name_or_number in MODE_NAMES:
            return name_or_number
        raise ValueError(f"copter mode: {name_or_number} is no ArduCopter mode number (see ArduCopter/mode.h)")
    key = str(name_or_number).strip().upper()
    if key in COPTER_MODES:
        return COPTER_MODES[key]
    try:
        return pf.ArduCopterProfile().custom_mode(FM[key])
    except (KeyError, pf.ModeError):
        raise ValueError(f"copter mode: {name_or_number!r} is neither an ArduCopter mode ({', '.join(COPTER_MODES)}) "
                         "nor a flight mode with a copter equivalent") from None


@dataclass
class Stream:
    rate_hz: float
    next_s: float = 0.0


@dataclass
class Takeoff:
    target_z: float
    start_s: float
    ramp_z: float
    stage: str = "spool"  # spool -> climb -> done

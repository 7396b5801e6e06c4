"""The mock autopilot's settings (:class:`AutopilotConfig`, PX4 parameter names in the comments)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from flightstack.link import profiles as pf
from flightstack.params import param

FM = pf.FlightMode
EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius: the local-frame <-> lat/lon mapping

# PX4's API ("onboard") link as measured on PX4 SIH (tools/results/px4_sitl/behaviour.md, idle machine: PX4 runs
# each stream ~1 % slow, e.g. ATTITUDE 99 Hz): about 400 msgs/s. The messages the onboard process uses
# (ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ODOMETRY, GLOBAL_POSITION_INT, EXTENDED_SYS_STATE, SYS_STATUS,
# HOME_POSITION, TIMESYNC) are always at these rates; the rest of PX4's volume only with ``px4_extra_streams``.
DEFAULT_RATES_HZ = {
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 5.0,
    "HOME_POSITION": 0.5,
    "ATTITUDE": 100.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "HIGHRES_IMU": 50.0,
    "ALTITUDE": 10.0,
    "VFR_HUD": 10.0,
    "ATTITUDE_TARGET": 10.0,
    "SERVO_OUTPUT_RAW": 10.0,
    "DISTANCE_SENSOR": 10.0,
    "GPS_RAW_INT": 8.0,
    "TIMESYNC": 10.0,
    "ESTIMATOR_STATUS": 1.0,
    "SCALED_PRESSURE": 1.0,
    "SYSTEM_TIME": 1.0,
    "BATTERY_STATUS": 0.5,
    "VIBRATION": 0.5,
}
# the extra streams (PX4's volume, not read by the onboard process); off with px4_extra_streams = False
EXTRA_STREAMS = ("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "HIGHRES_IMU", "ALTITUDE", "VFR_HUD", "ATTITUDE_TARGET",
                 "SERVO_OUTPUT_RAW", "DISTANCE_SENSOR", "GPS_RAW_INT", "ESTIMATOR_STATUS", "SCALED_PRESSURE",
                 "SYSTEM_TIME", "BATTERY_STATUS", "VIBRATION")
# the mock's rates before issue 17 (about 130 msgs/s; TIMESYNC requests at 1 Hz)
LEGACY_RATES_HZ = {"ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 30.0, "ODOMETRY": 30.0,
                   "GLOBAL_POSITION_INT": 10.0, "EXTENDED_SYS_STATE": 5.0, "SYS_STATUS": 2.0, "TIMESYNC": 1.0}
ESTIMATE_ERROR_MODELS = ("none", "px4")


PERSONALITIES = ("px4", "ardupilot")


class AutopilotConfigError(ValueError):
    """An invalid mock-autopilot option."""


@dataclass(frozen=True)
class AutopilotConfig:
    """Mock autopilot settings (PX4 parameter names in comments)."""

    host: str = "127.0.0.1"
    listen_port: int = 14580
    send_port: int = 14540
    system_id: int = 1
    component_id: int = 1
    plant_rate_hz: float = 200.0
    seed: int = 0
    wind_enu_mps: tuple[float, float, float] | None = None
    gust_std_mps: float = 0.0
    max_tilt_deg: float = 45.0  # MPC_TILTMAX_AIR (ArduCopter: ANGLE_MAX / 100)
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    home_lat_deg: float = 47.397742  # PX4 SITL default home
    home_lon_deg: float = 8.545594
    home_alt_amsl_m: float = 488.0
    offboard_loss_timeout_s: float = param(
        1.0, lo=0.0, hi=60.0, unit="s",
        doc="COM_OF_LOSS_T: OFFBOARD entry (armed) needs a setpoint newer than this (PX4, measured: one setpoint "
            "is enough; disarmed any mode change is accepted); in OFFBOARD a longer gap is the offboard-loss failsafe")
    failsafe_hold_s: float = 5.0  # COM_FAIL_ACT_T: hold before the failsafe action (land)
    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT
    takeoff_speed_mps: float = 1.5  # MPC_TKO_SPEED
    land_speed_mps: float = 0.7  # MPC_LAND_SPEED
    disarm_after_land_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    hover_thrust: float = 0.5  # MPC_THR_HOVER: SET_ATTITUDE_TARGET thrust that hovers
    initial_mode: str | None = None  # None: the personality's boot mode (PX4 AUTO.LOITER, ArduCopter STABILIZE)
    personality: str = "px4"  # "px4" or "ardupilot" (sim.autopilot_ardupilot)
    record: bool = True
    rates_hz: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    px4_extra_streams: bool = param(
        False, doc="also stream PX4's messages the onboard process does not read (ATTITUDE 100 Hz, HIGHRES_IMU 50 Hz, "
                   "...: PX4's whole ~400 msgs/s, measured). Off by default: the used ones alone (~185 msgs/s at "
                   "PX4's rates) keep the 2-core SITL's CPU (the full volume costs the mock +6 % and the onboard "
                   "link +5 % of a core, measured)")
    heartbeat_period_s: float = param(1.008, lo=0.1, hi=10.0, unit="s",
                                      doc="HEARTBEAT period before jitter (PX4 SIH idle: median interval 1.010 s)")
    heartbeat_jitter_s: float = param(
        0.004, lo=0.0, hi=2.0, unit="s",
        doc="each heartbeat interval is period + |N(0, jitter)| (seeded): 0.004 gives PX4's idle median 1.010 s / "
            "p95 1.015 s (measured); 0.35 gives the loaded machine's (15-35 % CPU steal) median ~1.25 s, p95 ~1.7 s, "
            "max ~2 s")
    heartbeat_on_change: bool = param(
        False, doc="send a heartbeat at once on an arming or mode change; PX4 does not (measured: the armed flag "
                   "shows with the next regular beat, 0-1 s after the ACK)")
    mode_ack_twice: bool = param(
        True, doc="DO_SET_MODE gets two COMMAND_ACKs as on PX4 (measured): ACCEPTED from the MAVLink receiver, then "
                  "the commander's verdict (ACCEPTED / TEMPORARILY_REJECTED); False: the verdict only")
    disarm_keeps_mode: bool = param(
        True, doc="after a disarm the mode returns to the last user-chosen armable mode (PX4, measured: OFFBOARD "
                  "after landing from OFFBOARD); False: AUTO.LOITER")
    estimate_error: str = param(
        "none", choices=ESTIMATE_ERROR_MODELS,
        doc="'px4': report the position estimate = truth + sim.estimator_error's model fitted to PX4 SIH "
            "(seeded by seed); 'none': exact truth. Default 'none' for now: the SITL flights' perception is "
            "still in the true frame and the planner has no clearance budget yet (issue 18), so 'px4' would "
            "make the suite's flights collide by design")

    def __post_init__(self) -> None:
        for name in ("listen_port", "send_port"):
            v = getattr(self, name)
            if not 0 <= int(v) <= 65535:
                raise AutopilotConfigError(f"{name}: {v}, expected 0..65535")
        if not 1 <= self.system_id <= 255:
            raise AutopilotConfigError(f"system_id: {self.system_id}, expected 1..255")
        if not (10.0 <= self.plant_rate_hz <= 2000.0):
            raise AutopilotConfigError(f"plant_rate_hz: {self.plant_rate_hz}, expected 10..2000")
        for name in ("offboard_loss_timeout_s", "failsafe_hold_s", "takeoff_alt_m",
                     "takeoff_speed_mps", "land_speed_mps", "disarm_after_land_s", "disarm_preflight_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise AutopilotConfigError(f"{name}: {v}, expected a finite number >= 0")
        if not (math.isfinite(self.max_tilt_deg) and 0.0 < self.max_tilt_deg < 90.0):
            raise AutopilotConfigError(f"max_tilt_deg: {self.max_tilt_deg}, expected 0 < max_tilt_deg < 90")
        if not 0.05 <= self.hover_thrust <= 0.95:
            raise AutopilotConfigError(f"hover_thrust: {self.hover_thrust}, expected 0.05..0.95")
        if self.personality not in PERSONALITIES:
            raise AutopilotConfigError(f"personality: {self.personality!r}, expected one of {PERSONALITIES}")
        if self.initial_mode is not None and self.personality == "px4":
            try:
                FM[self.initial_mode.upper()]
            except KeyError:
                raise AutopilotConfigError(f"initial_mode: {self.initial_mode!r} is not a flight mode") from None
        if self.estimate_error not in ESTIMATE_ERROR_MODELS:
            raise AutopilotConfigError(f"estimate_error: {self.estimate_error!r}, expected one of "
                                       f"{ESTIMATE_ERROR_MODELS}")
        for name, lo, hi in (("heartbeat_period_s", 0.1, 10.0), ("heartbeat_jitter_s", 0.0, 2.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise AutopilotConfigError(f"{name}: {v}, expected a finite number in {lo}..{hi} s")
        for k, v in self.rates_hz.items():
            if k not in DEFAULT_RATES_HZ or not (math.isfinite(v) and 0.0 <= v <= 500.0):
                raise AutopilotConfigError(f"rates_hz[{k!r}] = {v}: unknown stream or rate outside 0..500 Hz")

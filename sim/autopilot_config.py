"""The mock autopilot's settings (:class:`AutopilotConfig`, PX4 parameter names in the comments)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from flightstack.link import profiles as pf

FM = pf.FlightMode

DEFAULT_RATES_HZ = {
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "GLOBAL_POSITION_INT": 10.0,
    "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 2.0,
    "HOME_POSITION": 0.0,
    "ATTITUDE": 0.0,
    "POSITION_TARGET_LOCAL_NED": 0.0,
}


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
    offboard_loss_timeout_s: float = 1.0  # COM_OF_LOSS_T
    offboard_min_stream_s: float = 1.0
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

    def __post_init__(self) -> None:
        for name in ("listen_port", "send_port"):
            v = getattr(self, name)
            if not 0 <= int(v) <= 65535:
                raise AutopilotConfigError(f"{name}: {v}, expected 0..65535")
        if not 1 <= self.system_id <= 255:
            raise AutopilotConfigError(f"system_id: {self.system_id}, expected 1..255")
        if not (10.0 <= self.plant_rate_hz <= 2000.0):
            raise AutopilotConfigError(f"plant_rate_hz: {self.plant_rate_hz}, expected 10..2000")
        for name in ("offboard_loss_timeout_s", "offboard_min_stream_s", "failsafe_hold_s", "takeoff_alt_m",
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
        for k, v in self.rates_hz.items():
            if k not in DEFAULT_RATES_HZ or not (math.isfinite(v) and 0.0 <= v <= 500.0):
                raise AutopilotConfigError(f"rates_hz[{k!r}] = {v}: unknown stream or rate outside 0..500 Hz")

"""The mock PX4's extra streams: messages PX4 sends on its API link that the onboard process does not read
(HIGHRES_IMU, ALTITUDE, VFR_HUD, ATTITUDE_TARGET, SERVO_OUTPUT_RAW, DISTANCE_SENSOR, GPS_RAW_INT,
ESTIMATOR_STATUS, SCALED_PRESSURE, SYSTEM_TIME, BATTERY_STATUS, VIBRATION), so a client sees PX4's message
volume (~400 msgs/s, measured on PX4 SIH). Plausible values from the reported state; not a sensor model."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import frames
from sim.autopilot_config import EARTH_RADIUS_M

G_MPS2 = 9.80665
P0_HPA = 1013.25

__all__ = ["EXTRA_SENDERS"]


def _alt_amsl_m(ap: Any, st: Any) -> float:
    return float(ap.cfg.home_alt_amsl_m + st.pos_enu_m[2] - ap.home_enu_m[2])


def _pressure_hpa(alt_amsl_m: float) -> float:
    return P0_HPA * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def _highres_imu(ap: Any, st: Any, tb: int) -> None:
    q = frames.quat_enu_flu_to_ned_frd(st.quat_wxyz)
    r = frames.quat_to_rotation_matrix(q)
    acc = r.T @ (frames.enu_to_ned(st.acc_enu_mps2) - np.array([0.0, 0.0, G_MPS2]))  # specific force, body FRD
    w = frames.flu_to_frd(st.omega_flu_radps)
    alt = _alt_amsl_m(ap, st)
    ap._send("highres_imu", int(ap.t_s * 1e6), *map(float, acc), *map(float, w), 0.2, 0.0, 0.4,
             _pressure_hpa(alt), 0.0, alt, 25.0, 0x1FFF)


def _altitude(ap: Any, st: Any, tb: int) -> None:
    alt = _alt_amsl_m(ap, st)
    rel = float(st.pos_enu_m[2] - ap.home_enu_m[2])
    ap._send("altitude", int(ap.t_s * 1e6), alt, alt, float(-frames.enu_to_ned(st.pos_enu_m)[2]), rel, math.nan,
             math.nan)


def _vfr_hud(ap: Any, st: Any, tb: int) -> None:
    v = np.asarray(st.vel_enu_mps, float)
    gs = float(math.hypot(v[0], v[1]))
    hdg = int(round(math.degrees(frames.yaw_enu_to_ned(st.yaw_rad)) % 360.0)) % 360
    thr = 50 if ap.armed else 0
    ap._send("vfr_hud", gs, gs, hdg, thr, _alt_amsl_m(ap, st), float(v[2]))


def _attitude_target(ap: Any, st: Any, tb: int) -> None:
    q = frames.quat_enu_flu_to_ned_frd(st.quat_wxyz)
    ap._send("attitude_target", tb, 0, [float(c) for c in q], 0.0, 0.0, 0.0, 0.5 if ap.armed else 0.0)


def _servo_output_raw(ap: Any, st: Any, tb: int) -> None:
    pwm = 1500 if ap.armed else 900
    ap._send("servo_output_raw", int(ap.t_s * 1e6) & 0xFFFFFFFF, 0, pwm, pwm, pwm, pwm, 0, 0, 0, 0)


def _distance_sensor(ap: Any, st: Any, tb: int) -> None:
    h_cm = int(max(0.0, min(4000.0, (st.pos_enu_m[2] - ap.home_enu_m[2]) * 100.0)))
    ap._send("distance_sensor", tb, 10, 4000, h_cm, mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
             mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0)


def _gps_raw_int(ap: Any, st: Any, tb: int) -> None:
    rel = st.pos_enu_m - ap.home_enu_m
    lat = ap.cfg.home_lat_deg + math.degrees(rel[1] / EARTH_RADIUS_M)
    lon = ap.cfg.home_lon_deg + math.degrees(rel[0] / (EARTH_RADIUS_M * math.cos(math.radians(ap.cfg.home_lat_deg))))
    v = np.asarray(st.vel_enu_mps, float)
    ap._send("gps_raw_int", int(ap.t_s * 1e6), 3, int(round(lat * 1e7)), int(round(lon * 1e7)),
             int(round(_alt_amsl_m(ap, st) * 1000)), 70, 100, int(math.hypot(v[0], v[1]) * 100), 0, 10)


def _estimator_status(ap: Any, st: Any, tb: int) -> None:
    flags = 0x3FF  # attitude, velocity, position (horizontal rel/abs, vertical abs), ...: all good
    ap._send("estimator_status", int(ap.t_s * 1e6), flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.5, 0.5)


def _scaled_pressure(ap: Any, st: Any, tb: int) -> None:
    ap._send("scaled_pressure", tb, _pressure_hpa(_alt_amsl_m(ap, st)), 0.0, 2500)


def _system_time(ap: Any, st: Any, tb: int) -> None:
    ap._send("system_time", int(time.time() * 1e6), tb)


def _battery_status(ap: Any, st: Any, tb: int) -> None:
    ap._send("battery_status", 0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
             [16200] + [65535] * 9, 500 if ap.armed else 0, -1, -1, 95)


def _vibration(ap: Any, st: Any, tb: int) -> None:
    ap._send("vibration", int(ap.t_s * 1e6), 0.01, 0.01, 0.01, 0, 0, 0)


EXTRA_SENDERS: dict[str, Callable[[Any, Any, int], None]] = {
    "HIGHRES_IMU": _highres_imu, "ALTITUDE": _altitude, "VFR_HUD": _vfr_hud, "ATTITUDE_TARGET": _attitude_target,
    "SERVO_OUTPUT_RAW": _servo_output_raw, "DISTANCE_SENSOR": _distance_sensor, "GPS_RAW_INT": _gps_raw_int,
    "ESTIMATOR_STATUS": _estimator_status, "SCALED_PRESSURE": _scaled_pressure, "SYSTEM_TIME": _system_time,
    "BATTERY_STATUS": _battery_status, "VIBRATION": _vibration,
}

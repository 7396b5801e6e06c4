"""Typed MAVLink messages with unit- and frame-suffixed fields (ENU world, FLU body), validated decoding.

``MessageDecoder.decode(msg)`` turns a pymavlink message into one of the dataclasses below (already
converted from NED/FRD with :mod:`flightstack.link.frames`) or returns ``None``; a message with
non-finite or out-of-range content is *rejected*: counted in ``decoder.rejected`` (``"TYPE: reason"``)
and logged, never raised into the flight loop. Message types the decoder does not know are counted in
``decoder.ignored``.

The setpoint encoders/decoders (``position_target_from_setpoint`` / ``setpoint_from_position_target`` and
the attitude equivalents) implement SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET semantics for
both ends of the link (the onboard process and the mock autopilot).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import frames
from flightstack.link import profiles as pf
from flightstack.types import TrajectorySetpoint

logger = logging.getLogger(__name__)

MAX_POS_M = 1.0e5
MAX_VEL_MPS = 150.0
MAX_ACC_MPS2 = 200.0
MAX_RATE_RADPS = 50.0


class MessageRejectedError(ValueError):
    """A message whose content failed validation (the message names the field and the value)."""


# ----------------------------------------------------------------------------- typed messages
@dataclass(frozen=True)
class Heartbeat:
    system_id: int
    component_id: int
    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    mavlink_version: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class LocalPosition:
    t_boot_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray


@dataclass(frozen=True)
class Attitude:
    t_boot_s: float
    quat_wxyz: np.ndarray  # body FLU -> world ENU
    omega_flu_radps: np.ndarray


@dataclass(frozen=True)
class Odometry:
    t_usec: int
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray  # in the world frame (converted from the child frame)
    quat_wxyz: np.ndarray
    omega_flu_radps: np.ndarray
    reset_counter: int
    # (3,) position standard deviations (m, ENU axes) from pose_covariance's diagonal; NaN = not reported
    pos_sigma_enu_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))


@dataclass(frozen=True)
class ExtendedSysState:
    landed_state: pf.LandedState
    vtol_state: int


@dataclass(frozen=True)
class SysStatus:
    battery_voltage_v: float  # NaN = unknown
    battery_remaining_pct: float  # NaN = unknown
    load_pct: float
    drop_rate_comm_pct: float


@dataclass(frozen=True)
class HomePosition:
    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float
    pos_enu_m: np.ndarray


@dataclass(frozen=True)
class GlobalPosition:
    t_boot_s: float
    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float
    altitude_rel_m: float
    vel_enu_mps: np.ndarray
    yaw_enu_rad: float  # NaN = unknown


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int
    progress: int
    result_param2: int
    target_system: int
    target_component: int


@dataclass(frozen=True)
class Timesync:
    tc1_ns: int
    ts1_ns: int


@dataclass(frozen=True)
class AutopilotVersion:
    capabilities: int
    flight_sw_version: int
    vendor_id: int
    product_id: int
    uid: int


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str


@dataclass(frozen=True)
class AttitudeSetpoint:
    """SET_ATTITUDE_TARGET content in ENU/FLU; NaN entries / ``None`` = ignored by the type mask."""

    quat_wxyz: np.ndarray | None
    omega_flu_radps: np.ndarray  # NaN where ignored
    thrust: float  # normalised 0..1 (PX4), NaN if ignored


# ----------------------------------------------------------------------------- validation helpers
def _finite_vec(name: str, values: Any, limit: float) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if not np.isfinite(v).all():
        raise MessageRejectedError(f"{name}: non-finite value {v.tolist()}")
    if np.abs(v).max(initial=0.0) > limit:
        raise MessageRejectedError(f"{name}: {v.tolist()} exceeds the plausible range +-{limit:g}")
    return v


def _unit_quat(name: str, q_wxyz: Any) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    if q.shape != (4,) or not np.isfinite(q).all():
        raise MessageRejectedError(f"{name}: expected 4 finite numbers (w, x, y, z), got {q.tolist()}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 0.05:
        raise MessageRejectedError(f"{name}: quaternion norm {n:.4g}, expected 1")
    return q / n


def _range_int(name: str, value: Any, lo: int, hi: int) -> int:
    v = int(value)
    if not lo <= v <= hi:
        raise MessageRejectedError(f"{name}: {v} outside {lo}..{hi}")
    return v


# ----------------------------------------------------------------------------- decoding
def _heartbeat(m: Any) -> Heartbeat:
    return Heartbeat(
        system_id=int(m.get_srcSystem()),
        component_id=int(m.get_srcComponent()),
        mav_type=_range_int("HEARTBEAT.type", m.type, 0, 255),
        autopilot=_range_int("HEARTBEAT.autopilot", m.autopilot, 0, 255),
        base_mode=_range_int("HEARTBEAT.base_mode", m.base_mode, 0, 255),
        custom_mode=_range_int("HEARTBEAT.custom_mode", m.custom_mode, 0, 2**32 - 1),
        system_status=_range_int("HEARTBEAT.system_status", m.system_status, 0, 8),
        mavlink_version=int(m.mavlink_version),
    )


def _local_position(m: Any) -> LocalPosition:
    p = _finite_vec("LOCAL_POSITION_NED.x/y/z", [m.x, m.y, m.z], MAX_POS_M)
    v = _finite_vec("LOCAL_POSITION_NED.vx/vy/vz", [m.vx, m.vy, m.vz], MAX_VEL_MPS)
    return LocalPosition(m.time_boot_ms * 1e-3, frames.ned_to_enu(p), frames.ned_to_enu(v))


def _attitude_quaternion(m: Any) -> Attitude:
    q = _unit_quat("ATTITUDE_QUATERNION.q1..q4", [m.q1, m.q2, m.q3, m.q4])
    w = _finite_vec("ATTITUDE_QUATERNION.rates", [m.rollspeed, m.pitchspeed, m.yawspeed], MAX_RATE_RADPS)
    return Attitude(m.time_boot_ms * 1e-3, frames.quat_ned_frd_to_enu_flu(q), frames.frd_to_flu(w))


def _attitude(m: Any) -> Attitude:
    """ATTITUDE (what ArduPilot streams by default): NED/FRD Euler angles -> ENU/FLU quaternion."""
    rpy = _finite_vec("ATTITUDE.roll/pitch/yaw", [m.roll, m.pitch, m.yaw], 4.0 * math.pi)
    w = _finite_vec("ATTITUDE.rates", [m.rollspeed, m.pitchspeed, m.yawspeed], MAX_RATE_RADPS)
    q_ned = frames.quat_from_euler_zyx(float(rpy[0]), float(rpy[1]), float(rpy[2]))
    return Attitude(m.time_boot_ms * 1e-3, frames.quat_ned_frd_to_enu_flu(q_ned), frames.frd_to_flu(w))


def _odometry(m: Any) -> Odometry:
    if int(m.frame_id) not in (mavlink.MAV_FRAME_LOCAL_NED,):
        raise MessageRejectedError(f"ODOMETRY.frame_id: {m.frame_id}, expected MAV_FRAME_LOCAL_NED (1)")
    child = int(m.child_frame_id)
    if child not in (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
        raise MessageRejectedError(f"ODOMETRY.child_frame_id: {child}, expected BODY_FRD (12) or LOCAL_NED (1)")
    p = _finite_vec("ODOMETRY.x/y/z", [m.x, m.y, m.z], MAX_POS_M)
    q_ned = _unit_quat("ODOMETRY.q", list(m.q))
    v = _finite_vec("ODOMETRY.vx/vy/vz", [m.vx, m.vy, m.vz], MAX_VEL_MPS)
    w = _finite_vec("ODOMETRY.rates", [m.rollspeed, m.pitchspeed, m.yawspeed], MAX_RATE_RADPS)
    if child == mavlink.MAV_FRAME_BODY_FRD:
        v = frames.quat_to_rotation_matrix(q_ned) @ v  # body FRD -> world NED
    return Odometry(int(m.time_usec), frames.ned_to_enu(p), frames.ned_to_enu(v),
                    frames.quat_ned_frd_to_enu_flu(q_ned), frames.frd_to_flu(w), int(m.reset_counter),
                    _pose_sigma_enu(m.pose_covariance))


def _pose_sigma_enu(cov: Any) -> np.ndarray:
    """Position standard deviations (ENU axes, m) from ODOMETRY.pose_covariance (the upper triangle of the 6x6 pose
    covariance, row-major: x, y, z variances at 0, 6, 11; PX4 fills those from its estimator, NaN the rest:
    src/modules/mavlink/streams/ODOMETRY.hpp). Unknown (NaN first entry, as the message defines it), negative or
    non-finite variances read as NaN: the position itself is kept."""
    c = list(cov) if cov is not None else []
    if len(c) < 12 or not math.isfinite(float(c[0])):
        return np.full(3, np.nan)
    var_ned = np.array([float(c[0]), float(c[6]), float(c[11])])
    ok = np.isfinite(var_ned) & (var_ned >= 0.0) & (var_ned <= MAX_POS_M ** 2)
    sigma = np.where(ok, np.sqrt(np.where(ok, var_ned, 0.0)), np.nan)
    return sigma[[1, 0, 2]]  # N, E, D -> E, N, U (standard deviations: no sign)


def _extended_sys_state(m: Any) -> ExtendedSysState:
    return ExtendedSysState(pf.LandedState(_range_int("EXTENDED_SYS_STATE.landed_state", m.landed_state, 0, 4)),
                            int(m.vtol_state))


def _sys_status(m: Any) -> SysStatus:
    volt = math.nan if m.voltage_battery == 65535 else m.voltage_battery * 1e-3
    rem = math.nan if m.battery_remaining < 0 else float(_range_int("SYS_STATUS.battery_remaining",
                                                                    m.battery_remaining, 0, 100))
    return SysStatus(volt, rem, m.load * 0.1, m.drop_rate_comm * 0.01)


def _lat_lon(name: str, lat_e7: int, lon_e7: int) -> tuple[float, float]:
    lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise MessageRejectedError(f"{name}: latitude/longitude ({lat}, {lon}) out of range")
    return lat, lon


def _home_position(m: Any) -> HomePosition:
    lat, lon = _lat_lon("HOME_POSITION", m.latitude, m.longitude)
    p = _finite_vec("HOME_POSITION.x/y/z", [m.x, m.y, m.z], MAX_POS_M)
    return HomePosition(lat, lon, m.altitude * 1e-3, frames.ned_to_enu(p))


def _global_position(m: Any) -> GlobalPosition:
    lat, lon = _lat_lon("GLOBAL_POSITION_INT", m.lat, m.lon)
    v = np.array([m.vx, m.vy, m.vz], dtype=float) * 0.01
    yaw = math.nan if m.hdg == 65535 else float(frames.yaw_ned_to_enu(math.radians(m.hdg * 0.01)))
    return GlobalPosition(m.time_boot_ms * 1e-3, lat, lon, m.alt * 1e-3, m.relative_alt * 1e-3,
                          frames.ned_to_enu(v), yaw)


def _command_ack(m: Any) -> CommandAck:
    return CommandAck(int(m.command), int(m.result), int(getattr(m, "progress", 0) or 0),
                      int(getattr(m, "result_param2", 0) or 0), int(getattr(m, "target_system", 0) or 0),
                      int(getattr(m, "target_component", 0) or 0))


def _timesync(m: Any) -> Timesync:
    return Timesync(int(m.tc1), int(m.ts1))


def _autopilot_version(m: Any) -> AutopilotVersion:
    return AutopilotVersion(int(m.capabilities), int(m.flight_sw_version), int(m.vendor_id), int(m.product_id),
                            int(m.uid))


def _statustext(m: Any) -> StatusText:
    text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
    return StatusText(int(m.severity), text.rstrip("\x00"))


_DECODERS = {
    "HEARTBEAT": _heartbeat,
    "LOCAL_POSITION_NED": _local_position,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "ATTITUDE": _attitude,
    "ODOMETRY": _odometry,
    "EXTENDED_SYS_STATE": _extended_sys_state,
    "SYS_STATUS": _sys_status,
    "HOME_POSITION": _home_position,
    "GLOBAL_POSITION_INT": _global_position,
    "COMMAND_ACK": _command_ack,
    "TIMESYNC": _timesync,
    "AUTOPILOT_VERSION": _autopilot_version,
    "STATUSTEXT": _statustext,
}


class MessageDecoder:
    """pymavlink message -> typed message; counts accepted / rejected / ignored per type."""

    def __init__(self) -> None:
        self.accepted: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()

    @property
    def n_rejected(self) -> int:
        return sum(self.rejected.values())

    def decode(self, msg: Any) -> Any | None:
        mtype = msg.get_type()
        fn = _DECODERS.get(mtype)
        if fn is None:
            self.ignored[mtype] += 1
            return None
        try:
            out = fn(msg)
        except (MessageRejectedError, ValueError, TypeError, AttributeError) as exc:
            reason = str(exc)
            key = f"{mtype}: {reason.split(':')[0]}"
            self.rejected[key] += 1
            if self.rejected[key] in (1, 10, 100, 1000) or self.rejected[key] % 10000 == 0:
                logger.warning("rejected %s (%d so far): %s", mtype, self.rejected[key], reason)
            return None
        self.accepted[mtype] += 1
        return out


# ----------------------------------------------------------------------------- setpoints (both ways)
@dataclass(frozen=True)
class PositionTargetNed:
    """The field values of SET_POSITION_TARGET_LOCAL_NED (MAVLink's frame; ignored fields are 0)."""

    type_mask: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    afx: float
    afy: float
    afz: float
    yaw: float
    yaw_rate: float
    coordinate_frame: int = mavlink.MAV_FRAME_LOCAL_NED


def _sp_vec(name: str, v: Any, limit: float) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise MessageRejectedError(f"{name}: expected 3 values, got shape {a.shape}")
    if np.isinf(a).any():
        raise MessageRejectedError(f"{name}: infinite value in {a.tolist()} (use NaN for 'not set')")
    if np.nanmax(np.abs(a), initial=0.0) > limit:
        raise MessageRejectedError(f"{name}: {a.tolist()} exceeds +-{limit:g}")
    return a


def position_target_from_setpoint(sp: TrajectorySetpoint) -> PositionTargetNed:
    """ENU trajectory setpoint (NaN = not set) -> SET_POSITION_TARGET_LOCAL_NED fields and type_mask.

    Raises MessageRejectedError when nothing is set or a value is infinite / implausible."""
    pos = frames.enu_to_ned(_sp_vec("pos_enu_m", sp.pos_enu_m, MAX_POS_M))
    vel = frames.enu_to_ned(_sp_vec("vel_enu_mps", sp.vel_enu_mps, MAX_VEL_MPS))
    acc = frames.enu_to_ned(_sp_vec("acc_enu_mps2", sp.acc_enu_mps2, MAX_ACC_MPS2))
    yaw = float(sp.yaw_rad)
    rate = float(sp.yaw_rate_radps)
    if math.isinf(yaw) or math.isinf(rate):
        raise MessageRejectedError(f"yaw_rad/yaw_rate_radps: infinite ({yaw}, {rate})")
    mask = pf.position_type_mask(tuple(~np.isnan(pos)), tuple(~np.isnan(vel)), tuple(~np.isnan(acc)),
                                 not math.isnan(yaw), not math.isnan(rate))
    if mask & 0x1FF == 0x1FF:
        raise MessageRejectedError("setpoint: no position, velocity or acceleration component is set")
    z = np.nan_to_num
    return PositionTargetNed(
        mask,
        *(float(c) for c in z(pos)),
        *(float(c) for c in z(vel)),
        *(float(c) for c in z(acc)),
        0.0 if math.isnan(yaw) else float(frames.yaw_enu_to_ned(yaw)),
        0.0 if math.isnan(rate) else float(frames.yaw_rate_enu_to_ned(rate)),
    )


def setpoint_from_position_target(m: Any) -> TrajectorySetpoint:
    """SET_POSITION_TARGET_LOCAL_NED (pymavlink message or PositionTargetNed) -> ENU TrajectorySetpoint,
    NaN for every field the type_mask ignores. Raises MessageRejectedError (frame, force, non-finite, range)."""
    frame = int(m.coordinate_frame)
    if frame != mavlink.MAV_FRAME_LOCAL_NED:
        raise MessageRejectedError(f"coordinate_frame: {frame}, only MAV_FRAME_LOCAL_NED (1) is supported")
    mask = int(m.type_mask)
    if mask & pf.TYPE_MASK_FORCE_SET:
        raise MessageRejectedError(f"type_mask: {mask:#x} sets FORCE_SET (force setpoints are not supported)")
    if mask & 0x1FF == 0x1FF:
        raise MessageRejectedError(f"type_mask: {mask:#x} ignores position, velocity and acceleration")

    def pick(vals: list[float], bits: tuple[int, int, int], name: str, limit: float) -> np.ndarray:
        # a NaN in a used field means "not set" (as PX4 reads it); inf or huge values are rejected
        out = np.array([math.nan if mask & b else float(v) for v, b in zip(vals, bits, strict=True)])
        if np.isinf(out).any() or np.nanmax(np.abs(out), initial=0.0) > limit:
            raise MessageRejectedError(f"{name}: {out.tolist()} not finite or beyond +-{limit:g}")
        return out

    pos = pick([m.x, m.y, m.z], (1, 2, 4), "x/y/z", MAX_POS_M)
    vel = pick([m.vx, m.vy, m.vz], (8, 16, 32), "vx/vy/vz", MAX_VEL_MPS)
    acc = pick([m.afx, m.afy, m.afz], (64, 128, 256), "afx/afy/afz", MAX_ACC_MPS2)
    yaw = math.nan if mask & pf.TYPE_MASK_YAW_IGNORE else float(m.yaw)
    rate = math.nan if mask & pf.TYPE_MASK_YAW_RATE_IGNORE else float(m.yaw_rate)
    if math.isinf(yaw) or math.isinf(rate) or (not math.isnan(rate) and abs(rate) > MAX_RATE_RADPS):
        raise MessageRejectedError(f"yaw/yaw_rate: ({yaw}, {rate}) not finite or implausible")
    if np.isnan(pos).all() and np.isnan(vel).all() and np.isnan(acc).all():
        raise MessageRejectedError("setpoint: every used position/velocity/acceleration field is NaN")
    t = frames.ned_to_enu
    return TrajectorySetpoint(
        pos_enu_m=tuple(float(c) for c in t(pos)),
        vel_enu_mps=tuple(float(c) for c in t(vel)),
        acc_enu_mps2=tuple(float(c) for c in t(acc)),
        yaw_rad=math.nan if math.isnan(yaw) else float(frames.yaw_ned_to_enu(yaw)),
        yaw_rate_radps=math.nan if math.isnan(rate) else float(frames.yaw_rate_ned_to_enu(rate)),
    )


def attitude_target_fields(quat_wxyz: Any, thrust: float, omega_flu_radps: Any = None) -> dict[str, Any]:
    """ENU/FLU attitude + normalised thrust (0..1) -> SET_ATTITUDE_TARGET fields (type_mask, q, rates, thrust)."""
    q = _unit_quat("quat_wxyz", quat_wxyz)
    thrust = float(thrust)
    if not 0.0 <= thrust <= 1.0:
        raise MessageRejectedError(f"thrust: {thrust}, expected 0..1 (normalised)")
    mask = 0
    if omega_flu_radps is None:
        mask |= pf.ATT_MASK_RATES_IGNORE
        rates = np.zeros(3)
    else:
        rates = frames.flu_to_frd(_finite_vec("omega_flu_radps", omega_flu_radps, MAX_RATE_RADPS))
    return {"type_mask": mask, "q": [float(c) for c in frames.quat_enu_flu_to_ned_frd(q)],
            "body_roll_rate": float(rates[0]), "body_pitch_rate": float(rates[1]),
            "body_yaw_rate": float(rates[2]), "thrust": thrust}


def attitude_setpoint_from_target(m: Any) -> AttitudeSetpoint:
    """SET_ATTITUDE_TARGET -> ENU/FLU AttitudeSetpoint. Raises MessageRejectedError."""
    mask = int(m.type_mask)
    quat = None
    if not mask & pf.ATT_MASK_ATTITUDE_IGNORE:
        quat = frames.quat_ned_frd_to_enu_flu(_unit_quat("SET_ATTITUDE_TARGET.q", list(m.q)))
    rates = np.array([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate], dtype=float)
    for i, bit in enumerate((1, 2, 4)):
        if mask & bit:
            rates[i] = math.nan
    used = rates[~np.isnan(rates)]
    if used.size and (not np.isfinite(used).all() or np.abs(used).max() > MAX_RATE_RADPS):
        raise MessageRejectedError(f"SET_ATTITUDE_TARGET.body rates: {rates.tolist()} not finite / implausible")
    rates_flu = frames.frd_to_flu(rates)
    thrust = math.nan if mask & pf.ATT_MASK_THROTTLE_IGNORE else float(m.thrust)
    if not math.isnan(thrust) and not 0.0 <= thrust <= 1.0:
        raise MessageRejectedError(f"SET_ATTITUDE_TARGET.thrust: {thrust}, expected 0..1")
    if quat is None and np.isnan(rates).all():
        raise MessageRejectedError(f"SET_ATTITUDE_TARGET.type_mask: {mask:#x} ignores attitude and rates")
    return AttitudeSetpoint(quat, rates_flu, thrust)

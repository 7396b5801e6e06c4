"""The mock PX4's telemetry: HEARTBEAT, the position/attitude streams at their rates, HOME_POSITION,
AUTOPILOT_VERSION, TIMESYNC requests; a part of :class:`sim.autopilot.MockAutopilot`."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import frames
from flightstack.link import messages as msgs
from flightstack.link import profiles as pf
from sim.autopilot_config import EARTH_RADIUS_M
from sim.autopilot_px4_extra import EXTRA_SENDERS as _EXTRA_SENDERS

FM = pf.FlightMode

# AUTOPILOT_VERSION capabilities (the global-int target, SET_POSITION_TARGET_GLOBAL_INT, is not implemented)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # 1.14.0 official


class Px4Telemetry:
    """What the mock PX4 sends, at the configured rates (a telemetry freeze fault holds or silences it). A mixin
    of :class:`sim.autopilot.MockAutopilot`: the vehicle state and ``_send`` are the mock's."""

    def _base_mode(self) -> int:
        """As PX4 SIH reports it (measured): AUTO.LOITER 29 / 157 armed, AUTO.LAND 157, OFFBOARD 17 / 145 armed
        (custom | stabilize: no guided / auto flag), POSCTL 209 armed (+ manual input)."""
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in (FM.MANUAL, FM.STABILIZED, FM.ALTCTL, FM.POSCTL, FM.ACRO):
            flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        elif self.mode != FM.OFFBOARD:
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        return flags

    def _send_heartbeat(self) -> None:
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        if not self.armed and self._arm_denied_reason() is not None and not self.faults.deny_arm:
            status = mavlink.MAV_STATE_UNINIT  # PX4: disarmed in a mode that cannot arm (OFFBOARD, no stream)
        if self._failsafe_since is not None:
            status = mavlink.MAV_STATE_CRITICAL
        self._send("heartbeat", mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, self._base_mode(),
                   self.profile.custom_mode(self.mode), status, 3)

    def _telemetry_state(self) -> tuple[Any, float]:
        """(state, t_s) to report: the estimate (the plant state, plus the estimator-error model's position error
        when one is on); frozen during a 'stale' telemetry freeze."""
        if self.faults.telemetry_frozen(self.t_s) and self.faults.freeze_mode == "stale":
            if self._frozen_state is None:
                self._frozen_state = (self._estimate(), self.t_s)
            return self._frozen_state
        self._frozen_state = None
        return self._estimate(), self.t_s

    def _estimate(self) -> Any:
        st = self.plant.state
        if self.estimator is None:
            return st
        e = self.estimator.error_ned_m()
        return replace(st, pos_enu_m=st.pos_enu_m + frames.ned_to_enu(e))

    def _home_estimate_enu_m(self) -> Any:
        """Home in the estimate's local frame (PX4's origin is EKF2's start: off by the model's offset)."""
        if self.estimator is None:
            return self.home_enu_m
        return self.home_enu_m + frames.ned_to_enu(self.estimator.offset_ned_m)

    def _send_stream(self, name: str) -> None:
        st, t = self._telemetry_state()
        tb = int(t * 1000.0) & 0xFFFFFFFF
        if name == "LOCAL_POSITION_NED":
            p = frames.enu_to_ned(st.pos_enu_m)
            v = frames.enu_to_ned(st.vel_enu_mps)
            self._send("local_position_ned", tb, *map(float, p), *map(float, v))
        elif name == "ATTITUDE_QUATERNION":
            q = frames.quat_enu_flu_to_ned_frd(st.quat_wxyz)
            w = frames.flu_to_frd(st.omega_flu_radps)
            self._send("attitude_quaternion", tb, *map(float, q), *map(float, w), [0.0] * 4)
        elif name == "ATTITUDE":
            q = frames.quat_enu_flu_to_ned_frd(st.quat_wxyz)
            rpy = frames.euler_zyx_from_quat(q)
            w = frames.flu_to_frd(st.omega_flu_radps)
            self._send("attitude", tb, *map(float, rpy), *map(float, w))
        elif name == "ODOMETRY":
            # as PX4 sends it (measured): frame_id and child_frame_id MAV_FRAME_LOCAL_NED, velocity in NED
            q = frames.quat_enu_flu_to_ned_frd(st.quat_wxyz)
            p = frames.enu_to_ned(st.pos_enu_m)
            v = frames.enu_to_ned(st.vel_enu_mps)
            w = frames.flu_to_frd(st.omega_flu_radps)
            nan21 = [math.nan] + [0.0] * 20
            self._send("odometry", int(t * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
                       *map(float, p), [float(c) for c in q], *map(float, v), *map(float, w),
                       _PX4_POSE_COV if self.estimator is not None else nan21, nan21, 0, 0, 100)
        elif name == "GLOBAL_POSITION_INT":
            rel = st.pos_enu_m - self._home_estimate_enu_m()
            lat = self.cfg.home_lat_deg + math.degrees(rel[1] / EARTH_RADIUS_M)
            lon = self.cfg.home_lon_deg + math.degrees(rel[0] / (EARTH_RADIUS_M *
                                                                 math.cos(math.radians(self.cfg.home_lat_deg))))
            v = frames.enu_to_ned(st.vel_enu_mps)
            hdg = math.degrees(frames.yaw_enu_to_ned(st.yaw_rad)) % 360.0
            self._send("global_position_int", tb, int(round(lat * 1e7)), int(round(lon * 1e7)),
                       int(round((self.cfg.home_alt_amsl_m + rel[2]) * 1000)), int(round(rel[2] * 1000)),
                       *(int(round(c * 100)) for c in v), int(round(hdg * 100)) % 36000)
        elif name == "TIMESYNC":
            self._send("timesync", 0, self._now_ns())  # a request (tc1 = 0), as PX4 sends at 10 Hz
        elif name in _EXTRA_SENDERS:
            _EXTRA_SENDERS[name](self, st, tb)
        elif name == "EXTENDED_SYS_STATE":
            self._send_extended_sys_state()
        elif name == "SYS_STATUS":
            self._send_sys_status()
        elif name == "HOME_POSITION":
            self._send_home_position()
        elif name == "POSITION_TARGET_LOCAL_NED" and self._sp_traj is not None:
            t_ = msgs.position_target_from_setpoint(self._sp_traj)
            self._send("position_target_local_ned", tb, t_.coordinate_frame, t_.type_mask, t_.x, t_.y, t_.z, t_.vx,
                       t_.vy, t_.vz, t_.afx, t_.afy, t_.afz, t_.yaw, t_.yaw_rate)

    def _send_extended_sys_state(self) -> None:
        self._send("extended_sys_state", 0, int(self.landed_state))

    def _send_sys_status(self) -> None:
        sensors = 0b1111111  # gyro, accel, mag, abs pressure, diff pressure, gps, optical flow ... present
        self._send("sys_status", sensors, sensors, sensors, 250, 16200, 500, 95, 0, 0, 0, 0, 0, 0)

    def _send_home_position(self) -> None:
        p = frames.enu_to_ned(self.home_enu_m)
        self._send("home_position", int(round(self.cfg.home_lat_deg * 1e7)), int(round(self.cfg.home_lon_deg * 1e7)),
                   int(round(self.cfg.home_alt_amsl_m * 1000)), *map(float, p), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                   int(self.t_s * 1e6))

    def _send_autopilot_version(self) -> None:
        self._send("autopilot_version", CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC,
                   0x0011, 0x4D4F434B50583431, [0] * 18)

    def _emit_streams(self) -> None:
        if self.personality is not None:
            self.personality.emit()
            return
        t = self.t_s
        if t >= self._next_heartbeat - 1e-9:
            self._send_heartbeat()
            self.heartbeat_times_s.append(t)
            jitter = abs(float(self._hb_rng.standard_normal())) * self.cfg.heartbeat_jitter_s
            # scheduled from the last slot, not from this step: no drift from the plant-step quantisation
            self._next_heartbeat = max(self._next_heartbeat + self.cfg.heartbeat_period_s + jitter, t + 0.5)
        frozen = self.faults.telemetry_frozen(t) and self.faults.freeze_mode == "silent"
        for name, s in self.streams.items():
            if s.rate_hz <= 0.0 or t + 1e-9 < s.next_s:
                continue
            s.next_s = max(s.next_s + 1.0 / s.rate_hz, t)
            if not frozen:
                self._send_stream(name)


# PX4 SIH's EKF2 position standard deviations, as its ODOMETRY reports them (pose_covariance 0, 6, 11: the
# estimator's position variances; src/modules/mavlink/streams/ODOMETRY.hpp:118-120). Measured on real PX4 SIH
# flights from its logs (vehicle_local_position eph / epv, p50 0.29 / 0.29 m, p95 0.30 / 0.31 m:
# tools/results/clearance_fit.json); the reported deviation is below the true error's (2 sigma covered 97 % of the
# horizontal and 74 % of the vertical error there).
PX4_SIH_POS_SIGMA_NED_M = (0.29, 0.29, 0.29)


def pose_covariance_px4(sigma_ned_m: tuple[float, float, float] = PX4_SIH_POS_SIGMA_NED_M) -> list[float]:
    """ODOMETRY.pose_covariance as PX4 fills it: position variances at 0, 6, 11, NaN elsewhere (the attitude
    variances are left unknown here)."""
    cov = [math.nan] * 21
    cov[0], cov[6], cov[11] = (float(s) ** 2 for s in sigma_ned_m)
    return cov


_PX4_POSE_COV = pose_covariance_px4()  # built once: sent with every ODOMETRY (30 Hz)

"""ArduCopter personality for the mock autopilot (``flightstack sim-autopilot --personality ardupilot``).

A strategy object plugged into :class:`sim.autopilot.MockAutopilot`: the same rotorpy plant, the same UDP
MAVLink 2 transport, record and fault injection, with ArduCopter's protocol and mode logic. Facts below are
taken from the ArduPilot sources and docs (ArduCopter 4.5/4.6: ``mode.h``, ``mode_guided.cpp``,
``GCS_MAVLink_Copter.cpp``, ``takeoff.cpp``, ``GCS_Common.cpp``; the wiki pages "Copter Commands in Guided
Mode", "MAVLink Basics" and "Requesting Data From The Autopilot"):

- HEARTBEAT: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, ``custom_mode`` = the copter mode number
  (STABILIZE 0, ACRO 1, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6, CIRCLE 7, LAND 9, ..., POSHOLD 16,
  BRAKE 17, ...). ``base_mode`` as ``GCS_MAVLINK_Copter::base_mode()``: STABILIZE_ENABLED and
  MANUAL_INPUT_ENABLED always, GUIDED_ENABLED while the horizontal position controller runs (modeled: a
  position-controlled mode, armed and flying), SAFETY_ARMED when armed, CUSTOM_MODE_ENABLED.
  ``system_status``: CRITICAL on a failsafe, STANDBY while landed (``land_complete``), else ACTIVE.
- Modes: MAV_CMD_DO_SET_MODE (176, param1 custom-mode flag, param2 copter mode) and the SET_MODE message
  (ArduPilot ACKs it with COMMAND_ACK command = 11). Unknown or not simulated modes -> MAV_RESULT_FAILED.
- Arming (400): allowed from a GCS in STABILIZE/ACRO/ALT_HOLD/GUIDED/LOITER/POSHOLD (not LAND/RTL/BRAKE);
  failures answer MAV_RESULT_FAILED. Disarm in the air needs the force magic 21196. Armed on the ground
  without taking off -> disarmed after DISARM_DELAY (10 s; ``Copter::auto_disarm_check``). In LAND the
  vehicle disarms as soon as the land detector reports ``land_complete`` (``ModeLand::gps_run``).
- MAV_CMD_NAV_TAKEOFF (22): param7 = altitude above home (m), only when armed and landed, in a mode with a
  user takeoff (GUIDED, LOITER, POSHOLD; ALT_HOLD when param3 != 0); else MAV_RESULT_FAILED. The guided
  takeoff spools up (MOT_SPOOL_TIME), stays ``land_complete`` until lift-off, climbs at WPNAV_SPEED_UP and
  completes at the target altitude (EXTENDED_SYS_STATE: ON_GROUND -> TAKEOFF -> IN_AIR).
  ArduCopter switches GUIDED's sub mode on every new position/velocity target (``set_destination*``): a
  target that arrives before lift-off ends the takeoff and the vehicle stays on the ground
  (``is_disarmed_or_landed()`` -> ground handling). Companion computers therefore wait for the takeoff.
- SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET are used in GUIDED only (elsewhere silently ignored,
  counted here); no PX4-style setpoint stream is needed to enter GUIDED. ``type_mask`` as
  ``handle_message_set_position_target_local_ned``: a group (position, velocity, acceleration) with any
  ignore bit is ignored as a whole; pos+vel(+acc) -> PosVelAccel, vel(+acc) -> VelAccel, acc -> Accel,
  pos -> Pos; any other combination, FORCE_SET with acceleration, or a non-finite / implausible value ->
  "input is not valid so stop" (``mode_guided.init(true)``: brake and hold). SET_ATTITUDE_TARGET: the
  ``thrust`` field is a climb rate (0.5 = hold altitude, 1 = WPNAV_SPEED_UP, 0 = WPNAV_SPEED_DN) unless
  GUID_OPTIONS bit 3 (8) makes it thrust.
- GUID_TIMEOUT (3 s, ``ModeGuided::get_timeout_ms``): "only used for velocity, acceleration, angle control,
  and angular rates". With no new target for that long: VelAccel/Accel stop (hold where they stop),
  PosVelAccel drops its velocity/acceleration feed-forward and holds the last position target, Angle
  levels the vehicle at zero climb rate; Pos keeps its target (position targets never time out).
- Telemetry as ArduPilot streams it: message groups at SRx rates (POSITION: GLOBAL_POSITION_INT +
  LOCAL_POSITION_NED, EXTRA1: ATTITUDE, EXT_STAT: SYS_STATUS), REQUEST_DATA_STREAM (66) per group,
  MAV_CMD_SET_MESSAGE_INTERVAL (511) per message (ATTITUDE_QUATERNION and EXTENDED_SYS_STATE only when asked:
  they are in no default group), MAV_CMD_REQUEST_MESSAGE (512) / MAV_CMD_GET_HOME_POSITION (410) for
  HOME_POSITION and AUTOPILOT_VERSION, TIMESYNC answers, COMMAND_ACK for every command.
- Simplified: STABILIZE/ALT_HOLD/LOITER/POSHOLD/BRAKE hold position (no pilot sticks); RTL flies to home
  at the current altitude, then lands (no RTL_ALT climb); the land detector is "on the ground and still for
  LAND_DETECTOR_TRIGGER_SEC (1 s)"; there is no GCS/radio failsafe (FS_GCS_ENABLE = 0 is ArduPilot's default).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import frames
from flightstack.link import messages as msgs
from flightstack.link import profiles as pf
from flightstack.types import TrajectorySetpoint
from sim.autopilot_ardupilot_commands import ArduCopterCommands
from sim.autopilot_ardupilot_modes import (
    COPTER_MODES,
    DEFAULT_PARAMS,
    DEFAULT_STREAM_RATES_HZ,
    GUIDED,
    INTERVAL_MESSAGES,
    LAND,
    LAND_DETECTOR_TRIGGER_S,
    MODE_NAMES,
    POSITION_MODES,
    RTL,
    SIMULATED_MODES,
    STABILIZE,
    STREAM_GROUPS,
    Stream,
    Takeoff,
    copter_mode_number,
)

__all__ = ["COPTER_MODES", "MODE_NAMES", "ArduCopterPersonality", "copter_mode_number"]  # (re-exported here)

logger = logging.getLogger(__name__)

FM = pf.FlightMode
LS = pf.LandedState

class ArduCopterPersonality(ArduCopterCommands):
    """ArduCopter semantics for :class:`sim.autopilot.MockAutopilot` (which owns plant, link, record, faults).

    Hooks called by the mock: :meth:`handle` (every input message; True = consumed), :meth:`update` (every plant
    step, before it), :meth:`emit` (after it), :meth:`summary` (extra record fields).
    """

    name = "ardupilot"

    def __init__(self, ap: Any) -> None:
        self.ap = ap
        cfg = ap.cfg
        ap.profile = pf.ArduCopterProfile()
        ap.params = dict(DEFAULT_PARAMS)
        ap.params["DISARM_DELAY"] = float(cfg.disarm_preflight_s)
        init = cfg.initial_mode
        self.copter_mode = STABILIZE if init in (None, "") else copter_mode_number(init)
        if self.copter_mode not in SIMULATED_MODES:
            raise ValueError(f"initial_mode: {init!r} (copter mode {self.copter_mode}) is not simulated; "
                             f"expected one of {sorted(MODE_NAMES[m] for m in SIMULATED_MODES)}")
        ap.mode = self._flight_mode(self.copter_mode)
        self.land_complete = True
        self.submode: str | None = None  # GUIDED: takeoff, pos, posvelaccel, velaccel, accel, angle, stop
        self.takeoff: Takeoff | None = None
        self.target: TrajectorySetpoint | None = None
        self.target_s = -math.inf  # time of the latest guided target (GUID_TIMEOUT)
        self.angle: tuple[np.ndarray, float, bool] | None = None  # (quat ENU/FLU, climb m/s or thrust, use_thrust)
        self._hold_pos = np.asarray(ap.plant.state.pos_enu_m, float).copy()
        self._hold_yaw = float(ap.plant.state.yaw_rad)
        self._timed_out = False
        self._ground_since: float | None = None
        self._disarm_timer_s: float | None = None
        self._rtl_landing = False
        self._pilot_done = False
        self.n_ignored_setpoints = 0
        self.n_takeoffs_interrupted = 0
        self.streams: dict[str, Stream] = {name: Stream(0.0) for name in INTERVAL_MESSAGES}
        for _sid, (group, names) in STREAM_GROUPS.items():
            for n in names:
                self.streams[n].rate_hz = DEFAULT_STREAM_RATES_HZ[group]
        self._next_heartbeat = 0.0
        ap.landed_state = LS.ON_GROUND

    # ------------------------------------------------------------------ helpers
    def _flight_mode(self, number: int) -> pf.FlightMode:
        return self.ap.profile.decode_mode(number)

    def _p(self, name: str) -> float:
        return float(self.ap.params[name])

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.copter_mode, str(self.copter_mode))

    def _hold_here(self) -> None:
        st = self.ap.plant.state
        self._hold_pos = np.asarray(st.pos_enu_m, float).copy()
        self._hold_yaw = float(st.yaw_rad)

    def _taking_off(self) -> bool:
        """ModeGuided::is_taking_off (or a user takeoff in LOITER/POSHOLD still running)."""
        return self.takeoff is not None and self.takeoff.stage != "done"

    # ------------------------------------------------------------------ input
    def handle(self, m: Any) -> bool:
        """Handle one input message; False = leave it to the mock's common handling (TIMESYNC, PARAM_*)."""
        ap = self.ap
        mtype = m.get_type()
        if mtype in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"):
            if ap._for_us(m):
                self._on_target(m)
            return True
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if ap._for_us(m):
                self._on_command(m)
            return True
        if mtype == "SET_MODE":
            if int(m.target_system) in (0, ap.cfg.system_id):
                result = self._set_mode_common(int(m.base_mode), int(m.custom_mode), "set_mode message")
                ap._send("command_ack", mavlink.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, m.get_srcSystem(),
                         m.get_srcComponent())
                ap._event("command", command=mavlink.MAVLINK_MSG_ID_SET_MODE, result=result)
            return True
        if mtype == "REQUEST_DATA_STREAM":
            if ap._for_us(m):
                self._on_request_data_stream(int(m.req_stream_id), float(m.req_message_rate), int(m.start_stop))
            return True
        return False

    def _record_setpoint(self) -> None:
        ap = self.ap
        flying = self.copter_mode == GUIDED and ap.armed and not self.land_complete and not self._taking_off()
        # "OFFBOARD" = GUIDED and flying on targets: the gaps that matter (FlightMode.OFFBOARD is GUIDED)
        label = "OFFBOARD" if flying else f"{self.mode_name}_{'GROUND' if self.land_complete else 'AIR'}"
        ap.setpoint_times_s.append(time.monotonic() - ap._wall0 if ap._wall0 else ap.t_s)
        ap.setpoint_modes.append(label)

    def _on_target(self, m: Any) -> None:
        ap = self.ap
        mtype = m.get_type()
        if self.copter_mode != GUIDED:
            # GCS_MAVLINK_Copter: "exit if vehicle is not in Guided mode" (no reply)
            self.n_ignored_setpoints += 1
            ap._reject(mtype, f"ignored outside GUIDED (mode {self.mode_name})")
            return
        self._record_setpoint()
        try:
            if mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self._position_target(m)
            else:
                self._attitude_target(m)
        except msgs.MessageRejectedError as exc:
            ap._reject(mtype, str(exc).split(":")[0])
            self._guided_stop("invalid target")
            return
        self.target_s = ap.t_s
        self._timed_out = False
        if self.takeoff is not None and self.copter_mode == GUIDED:
            # set_destination*/set_velaccel/set_angle leave the TakeOff sub mode
            if self.land_complete and self._taking_off():
                self.n_takeoffs_interrupted += 1
                ap._event("takeoff_interrupted", reason=f"{mtype} before lift-off: staying on the ground")
            self.takeoff = None

    def _position_target(self, m: Any) -> None:
        frame = int(m.coordinate_frame)
        if frame != mavlink.MAV_FRAME_LOCAL_NED:
            # ArduCopter also takes LOCAL_OFFSET_NED / BODY_NED / BODY_OFFSET_NED; the mock supports LOCAL_NED only
            raise msgs.MessageRejectedError(f"coordinate_frame: {frame}, the mock supports MAV_FRAME_LOCAL_NED (1)")
        mask = int(m.type_mask)
        pos_ignore = bool(mask & pf.TYPE_MASK_POSITION_IGNORE)  # any bit of a group ignores the whole group
        vel_ignore = bool(mask & pf.TYPE_MASK_VELOCITY_IGNORE)
        acc_ignore = bool(mask & pf.TYPE_MASK_ACCELERATION_IGNORE)
        if mask & pf.TYPE_MASK_FORCE_SET and not acc_ignore:
            raise msgs.MessageRejectedError(f"type_mask: {mask:#x}: force setpoints are not supported")

        def vec(vals: list[float], name: str, limit: float) -> tuple[float, float, float]:
            v = np.asarray(vals, float)
            if not np.isfinite(v).all() or np.abs(v).max() > limit:
                raise msgs.MessageRejectedError(f"{name}: {v.tolist()} not finite or beyond +-{limit:g}")
            e = frames.ned_to_enu(v)
            return float(e[0]), float(e[1]), float(e[2])

        nan3 = (math.nan,) * 3
        pos = nan3 if pos_ignore else vec([m.x, m.y, m.z], "x/y/z", msgs.MAX_POS_M)
        vel = nan3 if vel_ignore else vec([m.vx, m.vy, m.vz], "vx/vy/vz", msgs.MAX_VEL_MPS)
        acc = nan3 if acc_ignore else vec([m.afx, m.afy, m.afz], "afx/afy/afz", msgs.MAX_ACC_MPS2)
        yaw = math.nan if mask & pf.TYPE_MASK_YAW_IGNORE else float(m.yaw)
        rate = math.nan if mask & pf.TYPE_MASK_YAW_RATE_IGNORE else float(m.yaw_rate)
        if not (math.isnan(yaw) or math.isfinite(yaw)) or not (math.isnan(rate) or abs(rate) <= msgs.MAX_RATE_RADPS):
            raise msgs.MessageRejectedError(f"yaw/yaw_rate: ({yaw}, {rate}) not finite or implausible")
        if not pos_ignore and not vel_ignore:
            sub = "posvelaccel"
        elif pos_ignore and not vel_ignore:
            sub = "velaccel"
        elif pos_ignore and vel_ignore and not acc_ignore:
            sub = "accel"
        elif not pos_ignore and vel_ignore and acc_ignore:
            sub = "pos"
        else:
            raise msgs.MessageRejectedError(f"type_mask: {mask:#x}: no supported position/velocity/acceleration "
                                            "combination")
        if sub == "posvelaccel" and acc_ignore:
            acc = (0.0, 0.0, 0.0)
        self.submode = sub
        self.target = TrajectorySetpoint(
            pos_enu_m=pos, vel_enu_mps=vel, acc_enu_mps2=acc,
            yaw_rad=math.nan if math.isnan(yaw) else float(frames.yaw_ned_to_enu(yaw)),
            yaw_rate_radps=math.nan if math.isnan(rate) else float(frames.yaw_rate_ned_to_enu(rate)))
        self.ap._sp_traj = self.target
        if sub != "pos":
            self._hold_here()  # where a velocity/acceleration target stops after GUID_TIMEOUT

    def _attitude_target(self, m: Any) -> None:
        mask = int(m.type_mask)
        if mask & pf.ATT_MASK_THROTTLE_IGNORE:
            raise msgs.MessageRejectedError(f"type_mask: {mask:#x}: the thrust field must not be ignored")
        if mask & pf.ATT_MASK_ATTITUDE_IGNORE:
            raise msgs.MessageRejectedError(f"type_mask: {mask:#x}: body-rate-only targets are not simulated")
        q = np.asarray(list(m.q), float)
        if not np.isfinite(q).all() or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise msgs.MessageRejectedError(f"q: {q.tolist()} is not a unit quaternion")
        thrust = float(m.thrust)
        if not math.isfinite(thrust):
            raise msgs.MessageRejectedError(f"thrust: {thrust} not finite")
        use_thrust = bool(int(self._p("GUID_OPTIONS")) & 8)
        if use_thrust:
            value = min(max(thrust, -1.0), 1.0)
        else:
            t = min(max(thrust, 0.0), 1.0)
            up, dn = self._p("WPNAV_SPEED_UP") / 100.0, self._p("WPNAV_SPEED_DN") / 100.0
            value = 0.0 if t == 0.5 else ((t - 0.5) * 2.0 * up if t > 0.5 else (0.5 - t) * 2.0 * -dn)
        self.submode = "angle"
        self.angle = (frames.quat_ned_frd_to_enu_flu(q / np.linalg.norm(q)), value, use_thrust)

    def _guided_stop(self, why: str) -> None:
        """mode_guided.init(true): velocity control with zero targets (brake, then hold)."""
        self.submode = "stop"
        self.target = None
        self.angle = None
        self._hold_here()
        self.ap._event("guided_stop", reason=why)

    # ------------------------------------------------------------------ per step
    def update(self) -> None:
        """One plant step of ArduCopter's mode logic: pilot fault, takeoff, land detector, auto disarm, plant."""
        ap = self.ap
        t = ap.t_s
        st = ap.plant.state
        pm = ap.faults.pilot_mode_change
        if pm is not None and not self._pilot_done and t >= pm[0]:
            self._pilot_done = True
            try:
                self._set_mode(copter_mode_number(pm[1]), "pilot")
            except ValueError as exc:
                logger.error("pilot_mode_change: %s", exc)
        z_rel = float(st.pos_enu_m[2] - ap.home_enu_m[2])
        vz = float(st.vel_enu_mps[2])
        to = self.takeoff
        if to is not None and ap.armed:
            if to.stage == "spool" and t - to.start_s >= self._p("MOT_SPOOL_TIME"):
                to.stage = "climb"
            if to.stage == "climb":
                up = self._p("WPNAV_SPEED_UP") / 100.0
                to.ramp_z = min(to.target_z, to.ramp_z + up * ap.dt_s)
                if self.land_complete and (z_rel > 0.05 or vz > 0.1 * up):
                    self._set_land_complete(False, "lift-off")
                if to.ramp_z >= to.target_z and abs(st.pos_enu_m[2] - to.target_z) < 0.1:
                    to.stage = "done"
                    self._hold_pos = np.array([self._hold_pos[0], self._hold_pos[1], to.target_z])
                    ap._event("takeoff_complete", z=round(float(st.pos_enu_m[2]), 3))
        # land detector (LAND_DETECTOR_TRIGGER_SEC): on the ground and still, not taking off
        still = bool(st.on_ground or (z_rel < 0.05 and abs(vz) < 0.2))
        if ap.armed and not self.land_complete and not self._taking_off() and still:
            self._ground_since = t if self._ground_since is None else self._ground_since
            if t - self._ground_since >= LAND_DETECTOR_TRIGGER_S:
                self._set_land_complete(True, "land detector")
        else:
            self._ground_since = None
        if not ap.armed:
            self.land_complete = bool(still)
        # disarm: LAND (and RTL's landing) at once, otherwise after DISARM_DELAY landed with motors idle
        if ap.armed and self.land_complete:
            if self.copter_mode == LAND or (self.copter_mode == RTL and self._rtl_landing):
                ap._statustext(mavlink.MAV_SEVERITY_INFO, "Landed: disarming")
                self._set_armed(False, "landed")
            elif not self._taking_off():
                self._disarm_timer_s = t if self._disarm_timer_s is None else self._disarm_timer_s
                delay = self._p("DISARM_DELAY")
                if delay > 0 and t - self._disarm_timer_s >= delay:
                    ap._statustext(mavlink.MAV_SEVERITY_INFO, "Disarming: landed, DISARM_DELAY")
                    self._set_armed(False, "DISARM_DELAY")
        else:
            self._disarm_timer_s = None
        self._update_landed_state()
        self._drive_plant()

    def _set_land_complete(self, value: bool, why: str) -> None:
        if value != self.land_complete:
            self.land_complete = value
            self.ap._event("land_complete", value=value, reason=why)
            if value:
                self._hold_here()
                self.takeoff = None

    def _update_landed_state(self) -> None:
        """GCS_MAVLINK_Copter::landed_state."""
        ap = self.ap
        if self.land_complete:
            new = LS.ON_GROUND
        elif self.copter_mode == LAND or (self.copter_mode == RTL and self._rtl_landing):
            new = LS.LANDING
        elif self._taking_off():
            new = LS.TAKEOFF
        else:
            new = LS.IN_AIR
        if new != ap.landed_state:
            ap._event("landed_state", old=ap.landed_state.name, new=new.name)
            ap.landed_state = new

    def _drive_plant(self) -> None:
        ap = self.ap
        if not ap.armed:
            return
        plant = ap.plant
        st = plant.state
        hold = TrajectorySetpoint.hold(self._hold_pos, self._hold_yaw)
        to = self.takeoff
        if to is not None and to.stage != "spool" and self.copter_mode != LAND:
            climbing = to.stage == "climb" and to.ramp_z < to.target_z
            plant.set_setpoint(TrajectorySetpoint(
                pos_enu_m=(float(self._hold_pos[0]), float(self._hold_pos[1]), float(to.ramp_z)),
                vel_enu_mps=(0.0, 0.0, self._p("WPNAV_SPEED_UP") / 100.0 if climbing else 0.0),
                acc_enu_mps2=(0.0, 0.0, 0.0), yaw_rad=self._hold_yaw))
            return
        if self.land_complete:  # is_disarmed_or_landed(): ground handling, motors at idle
            plant.set_setpoint(TrajectorySetpoint.hold(
                (self._hold_pos[0], self._hold_pos[1], min(float(st.pos_enu_m[2]), float(self._hold_pos[2]))),
                self._hold_yaw))
            return
        mode = self.copter_mode
        if mode == LAND or (mode == RTL and self._rtl_landing):
            plant.set_setpoint(TrajectorySetpoint(
                pos_enu_m=(float(self._hold_pos[0]), float(self._hold_pos[1]), math.nan),
                vel_enu_mps=(0.0, 0.0, -self._p("LAND_SPEED") / 100.0), yaw_rad=self._hold_yaw))
        elif mode == RTL:
            home = ap.home_enu_m
            z = max(float(self._hold_pos[2]), float(home[2]) + 0.5)
            plant.set_setpoint(TrajectorySetpoint.hold((home[0], home[1], z), self._hold_yaw))
            if np.linalg.norm(st.pos_enu_m[:2] - home[:2]) < 0.3 and float(np.linalg.norm(st.vel_enu_mps)) < 0.3:
                self._rtl_landing = True
                self._hold_here()
        elif mode == GUIDED:
            self._drive_guided(hold)
        else:  # STABILIZE/ACRO/ALT_HOLD/LOITER/POSHOLD/BRAKE with centred sticks: hold
            plant.set_setpoint(hold)

    def _drive_guided(self, hold: TrajectorySetpoint) -> None:
        ap = self.ap
        plant = ap.plant
        # GUID_TIMEOUT: ModeGuided::get_timeout_ms() = MAX(GUID_TIMEOUT, 0.1) s, "only used for velocity,
        # acceleration, angle control, and angular rates"; the wiki: "the vehicle will stop after 3 seconds if no
        # command is received" (Copter Commands in Guided Mode, SET_POSITION_TARGET_LOCAL_NED note)
        timed_out = ap.t_s - self.target_s > max(self._p("GUID_TIMEOUT"), 0.1)
        if timed_out and not self._timed_out and self.submode in ("posvelaccel", "velaccel", "accel", "angle"):
            self._timed_out = True
            ap._event("guided_timeout", submode=self.submode, gap_s=round(ap.t_s - self.target_s, 3))
            if self.submode in ("velaccel", "accel", "angle"):
                self._hold_here()
        sub = self.submode
        if sub == "pos" and self.target is not None:
            plant.set_setpoint(TrajectorySetpoint(pos_enu_m=self.target.pos_enu_m, vel_enu_mps=(0.0, 0.0, 0.0),
                                                  acc_enu_mps2=(0.0, 0.0, 0.0), yaw_rad=self._yaw(self.target)))
        elif sub == "posvelaccel" and self.target is not None:
            tg = self.target
            if self._timed_out:
                plant.set_setpoint(TrajectorySetpoint(pos_enu_m=tg.pos_enu_m, vel_enu_mps=(0.0, 0.0, 0.0),
                                                      acc_enu_mps2=(0.0, 0.0, 0.0), yaw_rad=self._yaw(tg)))
            else:
                plant.set_setpoint(TrajectorySetpoint(pos_enu_m=tg.pos_enu_m, vel_enu_mps=tg.vel_enu_mps,
                                                      acc_enu_mps2=tg.acc_enu_mps2, yaw_rad=self._yaw(tg),
                                                      yaw_rate_radps=tg.yaw_rate_radps))
        elif sub in ("velaccel", "accel") and self.target is not None and not self._timed_out:
            tg = self.target
            plant.set_setpoint(TrajectorySetpoint(pos_enu_m=(math.nan,) * 3, vel_enu_mps=tg.vel_enu_mps,
                                                  acc_enu_mps2=tg.acc_enu_mps2, yaw_rad=self._yaw(tg),
                                                  yaw_rate_radps=tg.yaw_rate_radps))
        elif sub == "angle" and self.angle is not None and not self._timed_out:
            q, value, use_thrust = self.angle
            st = plant.state
            if use_thrust:
                thrust_acc = 9.81 * max(value, 0.0) / self._p("MOT_THST_HOVER")
            else:
                tilt_cos = max(float(frames.quat_to_rotation_matrix(st.quat_wxyz)[2, 2]), 0.5)
                thrust_acc = (9.81 + 4.0 * (value - float(st.vel_enu_mps[2]))) / tilt_cos  # climb-rate P loop
            plant.set_attitude_setpoint(q, min(max(thrust_acc, 0.0), 30.0))
        else:  # "stop", timed-out velocity/acceleration/angle control, nothing received yet
            plant.set_setpoint(hold)

    def _yaw(self, tg: TrajectorySetpoint) -> float:
        return self._hold_yaw if math.isnan(tg.yaw_rad) else float(tg.yaw_rad)

    # ------------------------------------------------------------------ output
    def _base_mode(self) -> int:
        ap = self.ap
        flags = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | \
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if ap.armed and not self.land_complete and self.copter_mode in POSITION_MODES:
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def _send_heartbeat(self) -> None:
        status = mavlink.MAV_STATE_STANDBY if self.land_complete else mavlink.MAV_STATE_ACTIVE
        self.ap._send("heartbeat", mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, self._base_mode(),
                      self.copter_mode, status, 3)

    def emit(self) -> None:
        ap = self.ap
        t = ap.t_s
        if t >= self._next_heartbeat - 1e-9:
            self._send_heartbeat()
            self._next_heartbeat = t + 1.0
        frozen = ap.faults.telemetry_frozen(t) and ap.faults.freeze_mode == "silent"
        for name, s in self.streams.items():
            if s.rate_hz <= 0.0 or t + 1e-9 < s.next_s:
                continue
            s.next_s = max(s.next_s + 1.0 / s.rate_hz, t)
            if not frozen:
                ap._send_stream(name)

    def summary(self) -> dict[str, Any]:
        return {"personality": self.name, "copter_mode": self.mode_name, "guided_submode": self.submode,
                "land_complete": self.land_complete, "ignored_setpoints": self.n_ignored_setpoints,
                "takeoffs_interrupted": self.n_takeoffs_interrupted,
                "stream_rates_hz": {k: s.rate_hz for k, s in self.streams.items()}}

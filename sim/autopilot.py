"""Mock autopilot with a PX4 personality: real MAVLink 2 over UDP (pymavlink) driving a RotorpyPlant in real time.

Run as its own process: ``flightstack sim-autopilot`` (defaults like PX4 SITL's onboard link: listens on
127.0.0.1:14580, sends to 127.0.0.1:14540; every sender is answered too, as PX4 does).

What it implements (PX4 semantics, simplified where noted):

- HEARTBEAT at PX4's timing: period ``heartbeat_period_s`` (1.008 s) + |N(0, ``heartbeat_jitter_s``)| (seeded), no
  extra beat on a state change (an arming or mode change shows with the next regular beat, as measured on PX4);
  MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode as PX4 reports it (custom | stabilize, + guided | auto in the
  AUTO modes, + manual input in the manual modes, + armed: OFFBOARD 17 / 145 armed, AUTO.LOITER 29 / 157),
  custom_mode = PX4 main/sub mode packing; system_status UNINIT while disarmed in a mode that cannot arm.
- COMMAND_LONG / COMMAND_INT, each answered with COMMAND_ACK (DO_SET_MODE with two, ACCEPTED then the verdict,
  as PX4's MAVLink receiver and commander do; ``mode_ack_twice``): arm/disarm (400; disarm in the air needs
  the force magic 21196), set mode (176: OFFBOARD, POSCTL, AUTO.LOITER, AUTO.LAND, AUTO.TAKEOFF, ...),
  takeoff (22, param7 AMSL, NaN = MIS_TAKEOFF_ALT), land (21), message interval (511), request message (512:
  AUTOPILOT_VERSION, HOME_POSITION and the streamed messages), 520 (autopilot capabilities).
  PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET over a small parameter table.
- Telemetry at PX4's API-link rates (:data:`sim.autopilot_config.DEFAULT_RATES_HZ`, measured on PX4 SIH):
  ATTITUDE 100 Hz, ATTITUDE_QUATERNION / HIGHRES_IMU / GLOBAL_POSITION_INT 50 Hz, LOCAL_POSITION_NED / ODOMETRY
  30 Hz (ODOMETRY as PX4 sends it: frame_id and child_frame_id MAV_FRAME_LOCAL_NED, velocity in NED), TIMESYNC
  requests / ALTITUDE / VFR_HUD / ... 10 Hz, EXTENDED_SYS_STATE / SYS_STATUS 5 Hz, ... (the ones the onboard
  process does not read only with ``px4_extra_streams``); TIMESYNC answers.
- Position estimate: exact truth, or (``estimate_error="px4"``) truth + :mod:`sim.estimator_error`'s seeded
  model fitted to PX4 SIH's EKF2 in LOCAL_POSITION_NED, ODOMETRY and GLOBAL_POSITION_INT; PX4 flies to its
  estimate, so position setpoints move the plant by the (slow part of the) error too. The record and the truth
  feed stay the plant's true state.
- Offboard rules (PX4's, measured): while armed OFFBOARD is accepted when a setpoint (SET_POSITION_TARGET_LOCAL_NED
  / SET_ATTITUDE_TARGET for this system) arrived within COM_OF_LOSS_T (1 s), otherwise TEMPORARILY_REJECTED;
  while disarmed any mode change is accepted. Armed in OFFBOARD, a gap longer than COM_OF_LOSS_T is a failsafe:
  hold (AUTO.LOITER) for ``failsafe_hold_s``, then land.
- Arming is refused in AUTO.LAND / AUTO.RTL, in OFFBOARD without a live setpoint stream, in the air, and
  when the deny-arm fault is set. Landing detected -> disarm after COM_DISARM_LAND (2 s); armed on the
  ground without taking off -> disarm after COM_DISARM_PRFLT (10 s). After a disarm the mode returns to the last
  user-chosen armable mode (OFFBOARD after landing from OFFBOARD, as PX4; ``disarm_keeps_mode``).
- The local frame (LOCAL_POSITION_NED, ODOMETRY, setpoints) is the simulator's world frame (origin at the
  world origin, not at the start); HOME_POSITION's x/y/z is the start position in it, and its
  latitude/longitude/altitude belong to that start position.
- Ground truth (t, pos_enu, quat_wxyz, vel_enu at plant rate) and setpoint arrival times are recorded and
  written by :meth:`MockAutopilot.save` (``trajectory.npz`` + ``autopilot.json``).
- Faults (:class:`sim.autopilot_faults.FaultConfig`): seeded drops, latency, telemetry freeze, pilot mode
  change at time T, deny-arm.
- ``AutopilotConfig(personality="ardupilot")`` swaps the PX4 logic for the ArduCopter personality
  (:mod:`sim.autopilot_ardupilot`: modes, commands, GUIDED targets, streams) on the same plant, link and record.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import messages as msgs
from flightstack.link import profiles as pf
from flightstack.link.connection import MavlinkConnection
from flightstack.types import TrajectorySetpoint
from sim.autopilot_config import DEFAULT_RATES_HZ, EXTRA_STREAMS, PERSONALITIES, AutopilotConfig, AutopilotConfigError
from sim.autopilot_faults import DelayLine, FaultConfig
from sim.autopilot_process import autopilot_process, spawn
from sim.autopilot_px4_commands import Px4Commands
from sim.autopilot_px4_telemetry import CAPABILITIES, EARTH_RADIUS_M, PX4_VERSION, Px4Telemetry
from sim.estimator_error import EstimatorError

# re-exported: the commands, the SITL harness and the tests import these from here
__all__ = ["CAPABILITIES", "DEFAULT_RATES_HZ", "EARTH_RADIUS_M", "PERSONALITIES", "PX4_VERSION", "AutopilotConfig",
           "AutopilotConfigError", "MockAutopilot", "autopilot_process", "spawn"]

logger = logging.getLogger(__name__)

FM = pf.FlightMode
LS = pf.LandedState


@dataclass
class _Stream:
    rate_hz: float
    next_s: float = 0.0


class MockAutopilot(Px4Commands, Px4Telemetry):
    """The mock PX4. ``run()`` blocks until ``stop()`` (or a duration); ``save(dir)`` writes the record.

    Thread-safety: ``run`` owns everything; ``stop`` may be called from any thread or a signal handler.
    """

    def __init__(self, config: AutopilotConfig | None = None, faults: FaultConfig | None = None,
                 plant: Any = None) -> None:
        self.cfg = config or AutopilotConfig()
        self.faults = faults or FaultConfig()
        self.profile = pf.PX4Profile()
        if plant is None:
            from sim.plant import RotorpyPlant

            plant = RotorpyPlant(seed=self.cfg.seed, wind=self.cfg.wind_enu_mps, rate_hz=self.cfg.plant_rate_hz,
                                 gust_std_mps=self.cfg.gust_std_mps, max_tilt_rad=math.radians(self.cfg.max_tilt_deg),
                                 record=False)
        self.plant = plant
        self.dt_s = 1.0 / self.cfg.plant_rate_hz
        self.plant.reset(np.asarray(self.cfg.start_enu_m, float), self.cfg.start_yaw_rad, armed=False)
        self.home_enu_m = np.asarray(self.cfg.start_enu_m, float).copy()
        rng = np.random.default_rng(self.faults.seed)
        f = self.faults
        self._in = DelayLine(f.drop_rate, f.latency_s, f.jitter_s, np.random.default_rng(rng.integers(2**63)))
        self._out = DelayLine(f.drop_rate, f.latency_s, f.jitter_s, np.random.default_rng(rng.integers(2**63)))
        self._stop = threading.Event()
        self.conn: MavlinkConnection | None = None
        self.decoder = msgs.MessageDecoder()
        self.rejected: dict[str, int] = {}
        self.params: dict[str, float] = {
            "COM_OF_LOSS_T": self.cfg.offboard_loss_timeout_s,
            "MIS_TAKEOFF_ALT": self.cfg.takeoff_alt_m,
            "MPC_TKO_SPEED": self.cfg.takeoff_speed_mps,
            "MPC_LAND_SPEED": self.cfg.land_speed_mps,
            "COM_DISARM_LAND": self.cfg.disarm_after_land_s,
            "COM_DISARM_PRFLT": self.cfg.disarm_preflight_s,
            "COM_FAIL_ACT_T": self.cfg.failsafe_hold_s,
            "MPC_THR_HOVER": self.cfg.hover_thrust,
            "NAV_RCL_ACT": 0.0,
            "COM_RCL_EXCEPT": 4.0,
        }
        # vehicle state
        self.mode = FM[(self.cfg.initial_mode if self.cfg.personality == "px4" and self.cfg.initial_mode
                        else "HOLD").upper()]  # another personality sets its own boot mode below
        self.armed = False
        self.landed_state = LS.ON_GROUND
        self.t_s = 0.0  # simulated time since start == wall time since start when keeping up
        self._k = 0  # plant steps taken (t_s = k * dt_s, plus any skipped lag)
        self._sp_last_s = -math.inf
        self._sp_kind: str | None = None
        self._sp_traj: TrajectorySetpoint | None = None
        self._sp_att: msgs.AttitudeSetpoint | None = None
        self._failsafe_since: float | None = None
        self._mode_entered_s = 0.0
        self._ground_since: float | None = 0.0
        self._armed_since: float | None = None
        self._took_off = False
        self._takeoff_target_z = 0.0
        self._takeoff_ramp_z = 0.0
        self._takeoff_request_z: float | None = None
        self._pilot_done = False
        self._frozen_state: Any = None
        self._user_mode = self.mode  # the last mode chosen by a command / the pilot that allows arming
        self.streams = {k: _Stream(v if self.cfg.px4_extra_streams or k not in EXTRA_STREAMS else 0.0)
                        for k, v in self.cfg.rates_hz.items()}
        self._next_heartbeat = 0.0
        self._hb_rng = np.random.default_rng([self.cfg.seed, 0x4842])  # heartbeat jitter, seeded
        self.heartbeat_times_s: list[float] = []  # simulated time of every heartbeat sent
        self.estimator: EstimatorError | None = (
            EstimatorError(seed=int(np.random.default_rng([self.cfg.seed, 0x4553]).integers(2**63)))
            if self.cfg.estimate_error == "px4" else None)
        # records
        self._rec_t: list[float] = []
        self._rec_pos: list[np.ndarray] = []
        self._rec_q: list[np.ndarray] = []
        self._rec_vel: list[np.ndarray] = []
        self.setpoint_times_s: list[float] = []
        self.setpoint_modes: list[str] = []
        self.events: list[dict[str, Any]] = []
        self.n_overruns = 0
        self.max_lag_skip_s = 2.0  # behind real time by more than this: give up catching up
        self.max_lag_s = 0.0
        self._wall0 = 0.0
        self._set_plant_hold()
        self.personality: Any = None  # a non-PX4 personality's hooks: handle / update / emit / summary
        if self.cfg.personality == "ardupilot":
            from sim.autopilot_ardupilot import ArduCopterPersonality

            try:
                self.personality = ArduCopterPersonality(self)
            except ValueError as exc:
                raise AutopilotConfigError(str(exc)) from None

    # ------------------------------------------------------------------ public
    def stop(self) -> None:
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def open(self) -> MavlinkConnection:
        if self.conn is None:
            self.conn = MavlinkConnection(f"udpin://{self.cfg.host}:{self.cfg.listen_port}",
                                          source_system=self.cfg.system_id, source_component=self.cfg.component_id,
                                          peer=(self.cfg.host, self.cfg.send_port) if self.cfg.send_port else None)
        return self.conn

    def run(self, duration_s: float | None = None) -> None:
        """Real-time loop: drain input, step the state machine and the plant, emit telemetry; until stop()."""
        self.open()
        self._wall0 = time.monotonic()
        self._event("start", listen=self.cfg.listen_port, send=self.cfg.send_port)
        if self.cfg.record and not self._rec_t:
            st = self.plant.state
            self._rec_t.append(self.t_s)
            self._rec_pos.append(st.pos_enu_m)
            self._rec_q.append(st.quat_wxyz)
            self._rec_vel.append(st.vel_enu_mps)
        try:
            while not self._stop.is_set():
                now = time.monotonic() - self._wall0
                if duration_s is not None and now >= duration_s:
                    break
                # step the plant up to the wall clock; input is polled before every step so setpoint
                # arrival stamps stay within one step of their arrival even while catching up
                steps = 0
                while self.t_s + self.dt_s <= now + 1e-9 and steps < 50:
                    self._poll_input(time.monotonic() - self._wall0)
                    self._tick()
                    self._flush_output(time.monotonic() - self._wall0)
                    steps += 1
                if steps == 0:
                    self._poll_input(now)
                    self._flush_output(now)
                lag = now - self.t_s
                self.max_lag_s = max(self.max_lag_s, lag)
                if lag > self.max_lag_skip_s:
                    self.n_overruns += 1
                    logger.warning("mock autopilot %.2f s behind real time; skipping the plant ahead", lag)
                    self._skip_ahead(now)
                sleep = self._wall0 + self.t_s + self.dt_s - time.monotonic()
                if sleep > 0:
                    self._stop.wait(sleep)
        finally:
            self._event("stop")
            if self.conn is not None:
                self.conn.close()

    def record(self) -> dict[str, np.ndarray]:
        return {
            "t": np.asarray(self._rec_t, float),
            "pos_enu": np.asarray(self._rec_pos, float).reshape(-1, 3),
            "quat_wxyz": np.asarray(self._rec_q, float).reshape(-1, 4),
            "vel_enu": np.asarray(self._rec_vel, float).reshape(-1, 3),
            "setpoint_t": np.asarray(self.setpoint_times_s, float),
        }

    def summary(self) -> dict[str, Any]:
        sp = np.asarray(self.setpoint_times_s, float)
        gaps = np.diff(sp) if sp.size > 1 else np.zeros(0)
        in_off = np.array([a == "OFFBOARD" and b == "OFFBOARD" for a, b in
                           zip(self.setpoint_modes[:-1], self.setpoint_modes[1:], strict=True)], bool)
        hb = np.diff(np.asarray(self.heartbeat_times_s, float))
        return {
            "schema": "flightstack.sim_autopilot/1",
            "heartbeat_interval_s": ({"median": float(np.median(hb)), "max": float(hb.max()), "n": int(hb.size)}
                                     if hb.size else None),
            "config": {k: v for k, v in asdict(self.cfg).items()},
            "faults": asdict(self.faults),
            "duration_s": self.t_s,
            "monotonic_start_s": self._wall0,  # CLOCK_MONOTONIC of t = 0 (time_boot_ms, record t)
            "n_setpoints": int(sp.size),
            "setpoint_max_gap_s": float(gaps.max()) if gaps.size else None,
            "setpoint_max_gap_offboard_s": float(gaps[in_off].max()) if in_off.any() else None,
            "offboard_loss_failsafes": sum(1 for e in self.events if e["event"] == "failsafe"),
            "final": {"mode": self.mode.name, "armed": self.armed, "landed_state": self.landed_state.name,
                      "pos_enu_m": [float(v) for v in self.plant.state.pos_enu_m]},
            "events": self.events,
            "packets": {"in": self._in.n_in, "in_dropped": self._in.n_dropped, "out": self._out.n_in,
                        "out_dropped": self._out.n_dropped},
            "rejected": dict(self.decoder.rejected) | self.rejected,
            "overruns": self.n_overruns,
            "max_lag_s": self.max_lag_s,
            "estimate_error": ({"model": "none"} if self.estimator is None else
                               {"model": self.cfg.estimate_error, **self.estimator.to_dict()}),
            **(self.personality.summary() if self.personality is not None else {"personality": "px4"}),
        }

    def save(self, directory: str | Path) -> Path:
        """Write ``trajectory.npz`` (t, pos_enu, quat_wxyz, vel_enu, setpoint_t) and ``autopilot.json``."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        np.savez(d / "trajectory.npz", **self.record())
        (d / "autopilot.json").write_text(json.dumps(self.summary(), indent=1, default=_json_default))
        logger.info("mock autopilot record saved to %s", d)
        return d

    # ------------------------------------------------------------------ input
    def _poll_input(self, now: float) -> None:
        assert self.conn is not None
        for _ in range(200):
            try:
                m = self.conn.recv(timeout_s=0.0)
            except OSError as exc:
                logger.warning("receive failed: %s", exc)
                break
            if m is None:
                break
            self._in.push(now, m)
        for m in self._in.pop_due(now):
            try:
                self._handle(m)
            except Exception:  # noqa: BLE001 - a bad packet never stops the autopilot
                logger.exception("handling %s failed", m.get_type())
                self._reject(m.get_type(), "handler error")

    def _reject(self, mtype: str, reason: str) -> None:
        key = f"{mtype}: {reason}"
        self.rejected[key] = self.rejected.get(key, 0) + 1
        if self.rejected[key] in (1, 10, 100, 1000):
            logger.warning("rejected %s (%d so far)", key, self.rejected[key])

    def _for_us(self, m: Any) -> bool:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        return ts in (0, self.cfg.system_id) and tc in (0, self.cfg.component_id)

    def _handle(self, m: Any) -> None:
        if self.personality is not None and self.personality.handle(m):
            return
        mtype = m.get_type()
        if mtype in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"):
            if not self._for_us(m):
                return
            try:
                if mtype == "SET_POSITION_TARGET_LOCAL_NED":
                    sp = msgs.setpoint_from_position_target(m)
                    self._sp_traj, self._sp_att, self._sp_kind = sp, None, "trajectory"
                else:
                    att = msgs.attitude_setpoint_from_target(m)
                    if att.quat_wxyz is None or math.isnan(att.thrust):
                        raise msgs.MessageRejectedError("SET_ATTITUDE_TARGET: attitude and thrust are required")
                    self._sp_att, self._sp_traj, self._sp_kind = att, None, "attitude"
            except msgs.MessageRejectedError as exc:
                self._reject(mtype, str(exc).split(":")[0])
                return
            self._on_setpoint()
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(m):
                self._handle_command(m)
        elif mtype == "TIMESYNC":
            if m.tc1 == 0:
                self._send("timesync", self._now_ns(), m.ts1)
        elif mtype == "PARAM_REQUEST_READ":
            if self._for_us(m):
                self._param_read(m)
        elif mtype == "PARAM_REQUEST_LIST":
            if self._for_us(m):
                for i, name in enumerate(self.params):
                    self._send_param(name, i)
        elif mtype == "PARAM_SET" and self._for_us(m):
            self._param_set(m)

    def _skip_ahead(self, now_s: float) -> None:
        """Jump the simulation clock to the wall clock ``now_s`` after the mock fell too far behind. The lag is
        the simulator's (its process got no CPU), not the link's: the time of the last setpoint moves with the
        clock, so the offboard-loss check does not see the skipped time as a setpoint gap."""
        k_new = int(now_s / self.dt_s)
        skipped_s = (k_new - self._k) * self.dt_s
        self._k = k_new
        self.t_s = k_new * self.dt_s
        if math.isfinite(self._sp_last_s) and skipped_s > 0:
            self._sp_last_s = min(self._sp_last_s + skipped_s, self.t_s)

    def _on_setpoint(self) -> None:
        t = self.t_s
        self._sp_last_s = t
        self.setpoint_times_s.append(time.monotonic() - self._wall0 if self._wall0 else t)
        self.setpoint_modes.append(self.mode.name)
        if self.mode == FM.OFFBOARD and self.armed:
            self._apply_offboard_setpoint()

    def _stream_ok(self) -> bool:
        """PX4's offboard signal (offboardCheck): a setpoint arrived within COM_OF_LOSS_T; one is enough."""
        return self.t_s - self._sp_last_s <= self.cfg.offboard_loss_timeout_s

    # ------------------------------------------------------------------ state machine
    def _event(self, kind: str, **kw: Any) -> None:
        self.events.append({"t_s": round(self.t_s, 4), "event": kind, **kw})
        logger.info("t=%.2f %s %s", self.t_s, kind, kw or "")

    def _set_armed(self, armed: bool) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        self.plant.set_armed(armed)
        self._armed_since = self.t_s if armed else None
        self._took_off = False
        self._event("armed" if armed else "disarmed", mode=self.mode.name)
        if self.cfg.heartbeat_on_change:
            self._next_heartbeat = self.t_s  # PX4 does not: the change shows with the next regular beat
        if armed:
            self._set_plant_for_mode()
        elif self.cfg.disarm_keeps_mode:
            # PX4 (measured): back to the user's intended mode, e.g. OFFBOARD after landing from OFFBOARD
            if self.mode != self._user_mode:
                self._set_mode(self._user_mode, "disarm")
        elif self.mode in (FM.LAND, FM.TAKEOFF, FM.OFFBOARD):
            self._set_mode(FM.HOLD, "disarm")

    def _set_mode(self, mode: pf.FlightMode, source: str) -> None:
        if mode == self.mode:
            return
        old = self.mode
        self.mode = mode
        self._mode_entered_s = self.t_s
        if mode != FM.HOLD:
            self._failsafe_since = None
        if mode == FM.TAKEOFF:
            st = self.plant.state
            req = self._takeoff_request_z
            self._takeoff_target_z = req if req is not None else self.home_enu_m[2] + self.params["MIS_TAKEOFF_ALT"]
            self._takeoff_request_z = None
            self._takeoff_ramp_z = st.pos_enu_m[2]
        if source in ("command", "pilot") and mode not in (FM.LAND, FM.TAKEOFF, FM.RTL):
            self._user_mode = mode
        self._event("mode", old=old.name, new=mode.name, source=source)
        if self.cfg.heartbeat_on_change:
            self._next_heartbeat = self.t_s
        self._set_plant_for_mode()

    def _set_plant_hold(self) -> None:
        st = self.plant.state
        self._hold_pos = st.pos_enu_m.copy()
        self._hold_yaw = st.yaw_rad
        self.plant.set_setpoint(TrajectorySetpoint.hold(self._hold_pos, self._hold_yaw))

    def _set_plant_for_mode(self) -> None:
        if not self.armed:
            return
        st = self.plant.state
        if self.mode == FM.OFFBOARD:
            self._apply_offboard_setpoint()
        elif self.mode == FM.LAND:
            self._hold_pos = st.pos_enu_m.copy()
            self._hold_yaw = st.yaw_rad
            self.plant.set_setpoint(TrajectorySetpoint(
                pos_enu_m=(float(st.pos_enu_m[0]), float(st.pos_enu_m[1]), math.nan),
                vel_enu_mps=(0.0, 0.0, -self.cfg.land_speed_mps), yaw_rad=st.yaw_rad))
        elif self.mode == FM.TAKEOFF:
            self._hold_pos = st.pos_enu_m.copy()
            self._hold_yaw = st.yaw_rad
        else:  # HOLD, POSCTL (sticks centred), RTL (simplified: hold), others
            self._set_plant_hold()

    def _apply_offboard_setpoint(self) -> None:
        if self._sp_kind == "trajectory" and self._sp_traj is not None:
            sp = self._sp_traj
            if self.estimator is not None and not all(math.isnan(c) for c in sp.pos_enu_m):
                # PX4 flies to its estimate: the true target is the setpoint less the estimate's (slow) error
                e = self.estimator.slow_error_ned_m()
                e_enu = (e[1], e[0], -e[2])
                sp = replace(sp, pos_enu_m=tuple(float(c - d) for c, d in zip(sp.pos_enu_m, e_enu, strict=True)))
            self.plant.set_setpoint(sp)
        elif self._sp_kind == "attitude" and self._sp_att is not None:
            thrust_acc = 9.81 * self._sp_att.thrust / self.params["MPC_THR_HOVER"]
            self.plant.set_attitude_setpoint(self._sp_att.quat_wxyz, thrust_acc)

    def _update_state_machine(self) -> None:
        t = self.t_s
        st = self.plant.state
        # pilot takes over
        pm = self.faults.pilot_mode_change
        if pm is not None and not self._pilot_done and t >= pm[0]:
            self._pilot_done = True
            try:
                self._set_mode(FM[pm[1].upper()], "pilot")
            except KeyError:
                logger.error("pilot_mode_change: unknown mode %r", pm[1])
        # offboard loss failsafe
        if self.mode == FM.OFFBOARD and self.armed and t - self._sp_last_s > self.cfg.offboard_loss_timeout_s:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Failsafe activated: offboard signal lost, holding")
            self._event("failsafe", reason="offboard loss", gap_s=round(t - self._sp_last_s, 3))
            self._set_mode(FM.HOLD, "failsafe")
            self._failsafe_since = t
        if self.mode == FM.HOLD and self._failsafe_since is not None and \
                t - self._failsafe_since >= self.cfg.failsafe_hold_s:
            self._failsafe_since = None
            if self.armed and self.landed_state != LS.ON_GROUND:
                self._event("failsafe_action", action="land")
                self._set_mode(FM.LAND, "failsafe")
        # takeoff ramp
        if self.mode == FM.TAKEOFF and self.armed:
            self._takeoff_ramp_z = min(self._takeoff_target_z, self._takeoff_ramp_z + self.cfg.takeoff_speed_mps *
                                       self.dt_s)
            climbing = self._takeoff_ramp_z < self._takeoff_target_z
            self.plant.set_setpoint(TrajectorySetpoint(
                pos_enu_m=(float(self._hold_pos[0]), float(self._hold_pos[1]), float(self._takeoff_ramp_z)),
                vel_enu_mps=(0.0, 0.0, self.cfg.takeoff_speed_mps if climbing else 0.0), yaw_rad=self._hold_yaw))
            if not climbing and abs(st.pos_enu_m[2] - self._takeoff_target_z) < 0.1:
                self._set_mode(FM.HOLD, "takeoff complete")
        # landed state
        on_ground = bool(st.on_ground or (st.pos_enu_m[2] - self.home_enu_m[2] < 0.03
                                          and abs(st.vel_enu_mps[2]) < 0.2 and not self._climb_commanded()))
        if on_ground:
            if self._ground_since is None:
                self._ground_since = t
        else:
            self._ground_since = None
            if st.pos_enu_m[2] - self.home_enu_m[2] > 0.15:
                self._took_off = True
        grounded = self._ground_since is not None and t - self._ground_since >= 0.3
        if not self.armed:
            new_ls = LS.ON_GROUND if on_ground else LS.IN_AIR
        elif grounded:
            new_ls = LS.TAKEOFF if self.mode == FM.TAKEOFF else LS.ON_GROUND
        elif self.mode == FM.LAND:
            new_ls = LS.LANDING
        elif self.mode == FM.TAKEOFF:
            new_ls = LS.TAKEOFF
        elif on_ground:
            new_ls = self.landed_state  # touching down: wait for the 0.3 s confirmation
        else:
            new_ls = LS.IN_AIR
        if new_ls != self.landed_state:
            self._event("landed_state", old=self.landed_state.name, new=new_ls.name)
            self.landed_state = new_ls
        # auto disarm
        if self.armed and self.landed_state == LS.ON_GROUND and self._ground_since is not None:
            if self._took_off and t - self._ground_since >= self.cfg.disarm_after_land_s:
                self._statustext(mavlink.MAV_SEVERITY_INFO, "Landing detected, disarming")
                self._set_armed(False)
            elif (not self._took_off and self._armed_since is not None and self.cfg.disarm_preflight_s > 0
                  and t - self._armed_since >= self.cfg.disarm_preflight_s and self.mode != FM.TAKEOFF):
                self._statustext(mavlink.MAV_SEVERITY_INFO, "Disarming: no takeoff")
                self._set_armed(False)

    def _climb_commanded(self) -> bool:
        if self.mode == FM.TAKEOFF:
            return True
        if self.mode == FM.OFFBOARD and self._sp_traj is not None:
            z = self._sp_traj.pos_enu_m[2]
            vz = self._sp_traj.vel_enu_mps[2]
            return (not math.isnan(z) and z > self.home_enu_m[2] + 0.05) or (not math.isnan(vz) and vz > 0.05)
        if self.mode == FM.OFFBOARD and self._sp_att is not None:
            return self._sp_att.thrust > self.params["MPC_THR_HOVER"]
        return False

    def _tick(self) -> None:
        (self._update_state_machine if self.personality is None else self.personality.update)()
        self.plant.step(self.dt_s)
        if self.estimator is not None:
            self.estimator.step(self.dt_s)
        self._k += 1
        self.t_s = self._k * self.dt_s
        st = self.plant.state
        if self.cfg.record:
            self._rec_t.append(self.t_s)
            self._rec_pos.append(st.pos_enu_m)
            self._rec_q.append(st.quat_wxyz)
            self._rec_vel.append(st.vel_enu_mps)
        self._emit_streams()

    # ------------------------------------------------------------------ output
    def _now_ns(self) -> int:
        return int((time.monotonic() - self._wall0) * 1e9) if self._wall0 else int(self.t_s * 1e9)

    def _time_boot_ms(self) -> int:
        return int(self.t_s * 1000.0) & 0xFFFFFFFF

    def _send(self, name: str, *args: Any) -> None:
        assert self.conn is not None
        mav = self.conn.mav
        msg = getattr(mav, f"{name}_encode")(*args)
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        now = time.monotonic() - self._wall0
        if self._out.passthrough:
            self._out.n_in += 1
            self.conn.mavfile.write(buf)
        else:
            self._out.push(now, buf)

    def _flush_output(self, now: float) -> None:
        assert self.conn is not None
        for buf in self._out.pop_due(now):
            self.conn.mavfile.write(buf)

    def _statustext(self, severity: int, text: str) -> None:
        self._send("statustext", severity, text.encode()[:50], 0, 0)



def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")

"""Mock autopilot with a PX4 personality: real MAVLink 2 over UDP (pymavlink) driving a RotorpyPlant in real time.

Run as its own process: ``flightstack sim-autopilot`` (defaults like PX4 SITL's onboard link: listens on
127.0.0.1:14580, sends to 127.0.0.1:14540; every sender is answered too, as PX4 does).

What it implements (PX4 semantics, simplified where noted):

- HEARTBEAT 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode = custom-mode flag (+ armed flag, + the
  usual stabilize/guided/auto flags), custom_mode = PX4 main/sub mode packing.
- COMMAND_LONG / COMMAND_INT, each answered with COMMAND_ACK: arm/disarm (400; disarm in the air needs
  the force magic 21196), set mode (176: OFFBOARD, POSCTL, AUTO.LOITER, AUTO.LAND, AUTO.TAKEOFF, ...),
  takeoff (22, param7 AMSL, NaN = MIS_TAKEOFF_ALT), land (21), message interval (511), request message (512:
  AUTOPILOT_VERSION, HOME_POSITION and the streamed messages), 520 (autopilot capabilities).
  PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET over a small parameter table.
- Telemetry at PX4 onboard-link-like rates: ATTITUDE_QUATERNION 50 Hz, LOCAL_POSITION_NED 30 Hz,
  ODOMETRY 30 Hz (velocity in body FRD as PX4 sends it), GLOBAL_POSITION_INT 10 Hz, EXTENDED_SYS_STATE 5 Hz,
  SYS_STATUS 2 Hz; HOME_POSITION on request and when home changes; TIMESYNC answers (and 1 Hz requests).
- Offboard rules: OFFBOARD is refused unless setpoints (SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET
  for this system) have streamed for ``offboard_min_stream_s`` (1 s) without a gap; in OFFBOARD a gap
  longer than COM_OF_LOSS_T (1 s) is a failsafe: hold (AUTO.LOITER) for ``failsafe_hold_s``, then land.
- Arming is refused in AUTO.LAND / AUTO.RTL, in OFFBOARD without a live setpoint stream, in the air, and
  when the deny-arm fault is set. Landing detected -> disarm after COM_DISARM_LAND (2 s); armed on the
  ground without taking off -> disarm after COM_DISARM_PRFLT (10 s).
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
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import frames
from flightstack.link import messages as msgs
from flightstack.link import profiles as pf
from flightstack.link.commander import FORCE_DISARM_MAGIC
from flightstack.link.connection import MavlinkConnection
from flightstack.types import TrajectorySetpoint
from sim.autopilot_faults import DelayLine, FaultConfig

logger = logging.getLogger(__name__)

FM = pf.FlightMode
LS = pf.LandedState

EARTH_RADIUS_M = 6_378_137.0

# AUTOPILOT_VERSION capabilities (the global-int target, SET_POSITION_TARGET_GLOBAL_INT, is not implemented)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # 1.14.0 official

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


@dataclass
class _Stream:
    rate_hz: float
    next_s: float = 0.0


class MockAutopilot:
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
        self._sp_first_s: float | None = None  # start of the current uninterrupted setpoint stream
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
        self.streams = {k: _Stream(v) for k, v in self.cfg.rates_hz.items()}
        self._next_heartbeat = 0.0
        self._next_timesync = 0.5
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
                    self._k = int(now / self.dt_s)
                    self.t_s = self._k * self.dt_s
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
        return {
            "schema": "flightstack.sim_autopilot/1",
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

    def _on_setpoint(self) -> None:
        t = self.t_s
        if self._sp_first_s is None or t - self._sp_last_s > self.cfg.offboard_loss_timeout_s:
            self._sp_first_s = t
        self._sp_last_s = t
        self.setpoint_times_s.append(time.monotonic() - self._wall0 if self._wall0 else t)
        self.setpoint_modes.append(self.mode.name)
        if self.mode == FM.OFFBOARD and self.armed:
            self._apply_offboard_setpoint()

    def _stream_ok(self) -> bool:
        return (self._sp_first_s is not None and self.t_s - self._sp_last_s <= self.cfg.offboard_loss_timeout_s
                and self._sp_last_s - self._sp_first_s >= self.cfg.offboard_min_stream_s - 1e-9)

    # ------------------------------------------------------------------ commands
    def _handle_command(self, m: Any) -> None:
        cmd = int(m.command)
        p = [m.param1, m.param2, m.param3, m.param4,
             getattr(m, "param5", getattr(m, "x", 0)), getattr(m, "param6", getattr(m, "y", 0)),
             getattr(m, "param7", getattr(m, "z", 0))]
        p = [float(v) for v in p]
        if m.get_type() == "COMMAND_INT":
            p[4], p[5] = float(m.x) * 1e-7, float(m.y) * 1e-7
        handler = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: lambda p: self._request_mode(FM.HOLD, "loiter command"),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p: self._request_mode(FM.RTL, "rtl command"),
        }.get(cmd)
        if handler is None:
            result, post = mavlink.MAV_RESULT_UNSUPPORTED, None
        else:
            out = handler(p)
            result, post = out if isinstance(out, tuple) else (out, None)
        self._send("command_ack", cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if post is not None:
            post()
        self._event("command", command=cmd, result=result)

    def _cmd_arm(self, p: list[float]) -> int:
        if p[0] >= 0.5:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            reason = self._arm_denied_reason()
            if reason:
                self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Arming denied: {reason}")
                self._event("arm_denied", reason=reason)
                return mavlink.MAV_RESULT_DENIED
            self._set_armed(True)
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.landed_state != LS.ON_GROUND and int(round(p[1])) != FORCE_DISARM_MAGIC:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Disarming denied: not landed")
            self._event("disarm_denied", reason="in air")
            return mavlink.MAV_RESULT_DENIED
        self._set_armed(False)
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm_denied_reason(self) -> str | None:
        if self.faults.deny_arm:
            return "preflight checks failed"
        if self.mode in (FM.LAND, FM.RTL):
            return f"not in an armable mode ({self.mode.name})"
        if self.mode == FM.OFFBOARD and not self._stream_ok():
            return "offboard setpoints not streaming"
        if self.landed_state != LS.ON_GROUND:
            return "not landed"
        return None

    def _cmd_set_mode(self, p: list[float]) -> int:
        base, main, sub = int(p[0]), int(p[1]), int(p[2])
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._reject("COMMAND_LONG", "set mode without custom mode flag")
            return mavlink.MAV_RESULT_DENIED
        mode = self.profile.decode_mode(pf.px4_custom_mode(main & 0xFF, sub & 0xFF))
        if mode == FM.UNKNOWN:
            return mavlink.MAV_RESULT_DENIED
        return self._request_mode(mode, "command")

    def _request_mode(self, mode: pf.FlightMode, source: str) -> int:
        if mode == self.mode:
            return mavlink.MAV_RESULT_ACCEPTED
        if mode == FM.OFFBOARD and not self._stream_ok():
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Switching to Offboard is currently not available")
            self._event("mode_denied", mode=mode.name, reason="no offboard setpoint stream")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode not in (FM.HOLD, FM.POSCTL, FM.OFFBOARD, FM.LAND, FM.TAKEOFF, FM.RTL, FM.ALTCTL, FM.MANUAL,
                        FM.STABILIZED):
            return mavlink.MAV_RESULT_DENIED
        self._set_mode(mode, source)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, p: list[float]) -> int:
        if self.faults.deny_takeoff:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Takeoff denied: simulated check failure")
            self._event("takeoff_denied", reason="deny-takeoff fault")
            return mavlink.MAV_RESULT_FAILED
        alt_amsl = p[6]
        rel = self.cfg.takeoff_alt_m if math.isnan(alt_amsl) else alt_amsl - self.cfg.home_alt_amsl_m
        if not (0.1 <= rel <= 500.0):
            return mavlink.MAV_RESULT_DENIED
        self._takeoff_request_z = self.home_enu_m[2] + rel
        if self.mode == FM.TAKEOFF:  # already taking off: new target altitude
            self._takeoff_target_z = self._takeoff_request_z
            self._takeoff_request_z = None
        else:
            self._set_mode(FM.TAKEOFF, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, p: list[float]) -> int:
        self._set_mode(FM.LAND, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _message_name(self, msg_id: int) -> str | None:
        from flightstack.link.connection import mavlink_dialect

        cls = mavlink_dialect().mavlink_map.get(int(msg_id))
        return None if cls is None else cls.msgname

    def _cmd_message_interval(self, p: list[float]) -> int:
        name = self._message_name(int(p[0]))
        if name not in self.streams:
            return mavlink.MAV_RESULT_UNSUPPORTED if name != "HEARTBEAT" else mavlink.MAV_RESULT_ACCEPTED
        interval_us = p[1]
        if interval_us < 0:
            rate = 0.0
        elif interval_us == 0:
            rate = DEFAULT_RATES_HZ[name]
        else:
            rate = min(1e6 / interval_us, 250.0)
        self.streams[name].rate_hz = rate
        self.streams[name].next_s = self.t_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float]) -> Any:
        name = self._message_name(int(p[0]))
        senders = {
            "AUTOPILOT_VERSION": self._send_autopilot_version,
            "HOME_POSITION": self._send_home_position,
            "EXTENDED_SYS_STATE": self._send_extended_sys_state,
            "SYS_STATUS": self._send_sys_status,
            "LOCAL_POSITION_NED": lambda: self._send_stream("LOCAL_POSITION_NED"),
            "ATTITUDE_QUATERNION": lambda: self._send_stream("ATTITUDE_QUATERNION"),
            "ODOMETRY": lambda: self._send_stream("ODOMETRY"),
            "GLOBAL_POSITION_INT": lambda: self._send_stream("GLOBAL_POSITION_INT"),
            "HEARTBEAT": self._send_heartbeat,
        }
        fn = senders.get(name or "")
        if fn is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_ACCEPTED, fn

    def _cmd_capabilities(self, p: list[float]) -> Any:
        return mavlink.MAV_RESULT_ACCEPTED, self._send_autopilot_version

    # ------------------------------------------------------------------ parameters
    def _send_param(self, name: str, index: int) -> None:
        self._send("param_value", name.encode(), float(self.params[name]), mavlink.MAV_PARAM_TYPE_REAL32,
                   len(self.params), index)

    def _param_read(self, m: Any) -> None:
        names = list(self.params)
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if 0 <= m.param_index < len(names):
            self._send_param(names[m.param_index], m.param_index)
        elif pid in self.params:
            self._send_param(pid, names.index(pid))
        else:
            self._reject("PARAM_REQUEST_READ", f"unknown parameter {pid}")

    def _param_set(self, m: Any) -> None:
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if pid not in self.params or not math.isfinite(m.param_value):
            self._reject("PARAM_SET", f"unknown parameter or bad value {pid}")
            return
        self.params[pid] = float(m.param_value)
        self._send_param(pid, list(self.params).index(pid))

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
        self._next_heartbeat = self.t_s  # announce the change at once (PX4 waits for the next 1 Hz beat)
        if armed:
            self._set_plant_for_mode()
        elif self.mode in (FM.LAND, FM.TAKEOFF, FM.OFFBOARD):
            # PX4 falls back to the default mode once disarmed after landing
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
        self._event("mode", old=old.name, new=mode.name, source=source)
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
            self.plant.set_setpoint(self._sp_traj)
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
        if self.mode == FM.OFFBOARD and t - self._sp_last_s > self.cfg.offboard_loss_timeout_s:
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

    def _base_mode(self) -> int:
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in (FM.MANUAL, FM.STABILIZED, FM.ALTCTL, FM.POSCTL, FM.ACRO):
            flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        else:
            flags |= (mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                      | mavlink.MAV_MODE_FLAG_AUTO_ENABLED)
        return flags

    def _send_heartbeat(self) -> None:
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        if self._failsafe_since is not None:
            status = mavlink.MAV_STATE_CRITICAL
        self._send("heartbeat", mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, self._base_mode(),
                   self.profile.custom_mode(self.mode), status, 3)

    def _telemetry_state(self) -> tuple[Any, float]:
        """(plant state, t_s) to report: frozen during a 'stale' telemetry freeze."""
        if self.faults.telemetry_frozen(self.t_s) and self.faults.freeze_mode == "stale":
            if self._frozen_state is None:
                self._frozen_state = (self.plant.state, self.t_s)
            return self._frozen_state
        self._frozen_state = None
        return self.plant.state, self.t_s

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
            q = frames.quat_enu_flu_to_ned_frd(st.quat_wxyz)
            p = frames.enu_to_ned(st.pos_enu_m)
            v_body = frames.quat_to_rotation_matrix(q).T @ frames.enu_to_ned(st.vel_enu_mps)
            w = frames.flu_to_frd(st.omega_flu_radps)
            nan21 = [math.nan] + [0.0] * 20
            self._send("odometry", int(t * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                       *map(float, p), [float(c) for c in q], *map(float, v_body), *map(float, w), nan21, nan21,
                       0, 0, 100)
        elif name == "GLOBAL_POSITION_INT":
            rel = st.pos_enu_m - self.home_enu_m
            lat = self.cfg.home_lat_deg + math.degrees(rel[1] / EARTH_RADIUS_M)
            lon = self.cfg.home_lon_deg + math.degrees(rel[0] / (EARTH_RADIUS_M *
                                                                 math.cos(math.radians(self.cfg.home_lat_deg))))
            v = frames.enu_to_ned(st.vel_enu_mps)
            hdg = math.degrees(frames.yaw_enu_to_ned(st.yaw_rad)) % 360.0
            self._send("global_position_int", tb, int(round(lat * 1e7)), int(round(lon * 1e7)),
                       int(round((self.cfg.home_alt_amsl_m + rel[2]) * 1000)), int(round(rel[2] * 1000)),
                       *(int(round(c * 100)) for c in v), int(round(hdg * 100)) % 36000)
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
            self._next_heartbeat = t + 1.0
        if t >= self._next_timesync:
            self._send("timesync", 0, self._now_ns())
            self._next_timesync = t + 1.0
        frozen = self.faults.telemetry_frozen(t) and self.faults.freeze_mode == "silent"
        for name, s in self.streams.items():
            if s.rate_hz <= 0.0 or t + 1e-9 < s.next_s:
                continue
            s.next_s = max(s.next_s + 1.0 / s.rate_hz, t)
            if not frozen:
                self._send_stream(name)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@contextmanager
def autopilot_process(listen_port: int, send_port: int, *, save_dir: str | Path | None = None,
                      extra_args: Sequence[str] = (), env: dict[str, str] | None = None,
                      log_path: str | Path | None = None, stop_timeout_s: float = 10.0) -> Iterator[subprocess.Popen]:
    """``with autopilot_process(p_listen, p_send, save_dir=...) as proc:`` starts the mock autopilot process
    and, on exit, stops it with SIGTERM (so it saves its record), killing it after ``stop_timeout_s``."""
    log = open(log_path, "w") if log_path is not None else None  # noqa: SIM115 - closed below
    proc = spawn(listen_port, send_port, save_dir=save_dir, extra_args=extra_args, env=env, log_file=log)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=stop_timeout_s)
            except subprocess.TimeoutExpired:
                logger.error("mock autopilot pid %d ignored SIGTERM; killing it", proc.pid)
                proc.kill()
                proc.wait(timeout=5.0)
        if log is not None:
            log.close()


def spawn(listen_port: int, send_port: int, *, save_dir: str | Path | None = None,
          extra_args: Sequence[str] = (), env: dict[str, str] | None = None,
          log_file: Any = None) -> subprocess.Popen:
    """Start ``flightstack sim-autopilot`` as a child process (used by tests and the SITL harness)."""
    cmd = [sys.executable, "-m", "flightstack.cli", "sim-autopilot", "--listen-port", str(listen_port),
           "--send-port", str(send_port)]
    if save_dir is not None:
        cmd += ["--save", str(save_dir)]
    cmd += list(extra_args)
    return subprocess.Popen(cmd, env=env, stdout=log_file or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT if log_file else subprocess.DEVNULL)

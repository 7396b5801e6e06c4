"""Commander: the onboard process's MAVLink client (transport -> protocol -> commander).

``MavlinkConnection`` moves bytes, ``messages``/``profiles``/``frames`` define the protocol and the
ENU <-> NED boundary, and ``Commander`` runs a reader thread (decoding telemetry into a
:class:`VehicleTelemetry`, matching COMMAND_ACKs, answering TIMESYNC) plus a ticker thread (our 1 Hz
HEARTBEAT as an onboard controller, TIMESYNC requests). Every public call is bounded by a timeout.

Typical use::

    conn = MavlinkConnection("udpin://127.0.0.1:14540")
    with Commander(conn) as cmd:
        cmd.wait_heartbeat(timeout_s=5)
        cmd.set_message_interval("LOCAL_POSITION_NED", 50)
        for _ in range(20):                       # PX4 wants a setpoint stream before OFFBOARD
            cmd.send_trajectory_setpoint(TrajectorySetpoint.hold(p, yaw)); time.sleep(0.05)
        cmd.set_mode(FlightMode.OFFBOARD).check()
        cmd.arm().check()

With ArduPilot (``ArduCopterProfile``) ``OFFBOARD`` is GUIDED, ``takeoff()`` sends MAV_CMD_NAV_TAKEOFF with the
relative altitude and holds outgoing setpoints back until the autopilot reports the takeoff complete
(``setpoints_held()``, counted in ``n_setpoints_held``), and the ticker asks for LOCAL_POSITION_NED, ATTITUDE
(decoded like ATTITUDE_QUATERNION), EXTENDED_SYS_STATE and SYS_STATUS at the profile's rates.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.link import messages as msgs
from flightstack.link import profiles as pf
from flightstack.link.clock import TimesyncEstimator, monotonic_ns
from flightstack.link.connection import MavlinkConnection, mavlink_dialect
from flightstack.link.events import MSGID_EVENT, EventDecoder
from flightstack.link.events import source_ids as ev_source
from flightstack.types import TrajectorySetpoint

logger = logging.getLogger(__name__)

FORCE_DISARM_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm in flight (no pymavlink name)
TAKEOFF_HOLD_MAX_S = 60.0  # setpoints held back at most this long after an accepted ArduCopter takeoff
STREAM_REQUEST_RETRY_S = 2.0  # check each requested stream's rate this often; ask again if it is < 60 % of the request
STREAM_REQUEST_MAX_TRIES = 5  # then accept a slower stream (the autopilot may cap the rate)
# PX4 answers DO_SET_MODE twice: ACCEPTED from its MAVLink receiver (1-14 ms), then commander's verdict (3-18 ms,
# ACCEPTED or TEMPORARILY_REJECTED; measured on PX4 SITL): after the first ack wait this long for a later one
MODE_ACK_SETTLE_S = 0.15


class LinkTimeoutError(TimeoutError):
    """Nothing (heartbeat, ack, condition) arrived within the timeout."""


class CommandDeniedError(RuntimeError):
    """The autopilot answered a command with a result other than ACCEPTED."""


class MavResult(enum.IntEnum):
    """MAV_RESULT (pymavlink's values)."""

    ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
    TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    DENIED = mavlink.MAV_RESULT_DENIED
    UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
    FAILED = mavlink.MAV_RESULT_FAILED
    IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
    CANCELLED = getattr(mavlink, "MAV_RESULT_CANCELLED", 6)  # common.xml has it; pymavlink 2.4.50 does not


@dataclass(frozen=True)
class CommandResult:
    command: int
    result: int
    attempts: int

    @property
    def accepted(self) -> bool:
        return self.result == MavResult.ACCEPTED

    @property
    def result_name(self) -> str:
        try:
            return MavResult(self.result).name
        except ValueError:
            return f"UNKNOWN({self.result})"

    def check(self) -> CommandResult:
        """Raise CommandDeniedError unless accepted; returns self for chaining."""
        if not self.accepted:
            raise CommandDeniedError(f"command {self.command}: {self.result_name} after {self.attempts} attempt(s)")
        return self


def _nan3() -> np.ndarray:
    return np.full(3, math.nan)


@dataclass(frozen=True)
class VehicleTelemetry:
    """Latest vehicle state as the autopilot reports it, ENU world / FLU body.

    ``stamp_s``: our monotonic time (``time.monotonic()``) of the latest position/attitude update;
    ``t_boot_s``: the autopilot's time of that sample; ``*_age_s`` are computed when the snapshot is taken.
    """

    stamp_s: float = math.nan
    t_boot_s: float = math.nan
    pos_enu_m: np.ndarray = field(default_factory=_nan3)
    vel_enu_mps: np.ndarray = field(default_factory=_nan3)
    quat_wxyz: np.ndarray = field(default_factory=lambda: np.array([math.nan] * 4))
    omega_flu_radps: np.ndarray = field(default_factory=_nan3)
    pos_sigma_enu_m: np.ndarray = field(default_factory=_nan3)  # from ODOMETRY's covariance; NaN = not reported
    armed: bool = False
    mode: pf.FlightMode = pf.FlightMode.UNKNOWN
    custom_mode: int = 0
    base_mode: int = 0
    system_status: int = 0
    landed_state: pf.LandedState = pf.LandedState.UNDEFINED
    home_enu_m: np.ndarray | None = None
    home_altitude_amsl_m: float = math.nan
    battery_remaining_pct: float = math.nan
    heartbeat_age_s: float = math.inf
    position_age_s: float = math.inf
    attitude_age_s: float = math.inf
    n_rejected: int = 0

    @property
    def valid(self) -> bool:
        """Heartbeat seen and both position and attitude received."""
        return bool(np.isfinite(self.pos_enu_m).all() and np.isfinite(self.quat_wxyz).all()
                    and math.isfinite(self.heartbeat_age_s))

    @property
    def yaw_rad(self) -> float:
        from flightstack.link.frames import yaw_from_quat

        return float(yaw_from_quat(self.quat_wxyz))

    @property
    def in_air(self) -> bool:
        return self.landed_state in (pf.LandedState.IN_AIR, pf.LandedState.TAKEOFF, pf.LandedState.LANDING)


class Commander:
    """MAVLink client for one autopilot. Thread-safe; start with ``start()`` or a ``with`` block.

    Args:
        connection: an open :class:`MavlinkConnection`.
        profile: autopilot personality; ``None`` = chosen from the first autopilot HEARTBEAT.
        target_system: the autopilot's system id; ``None`` = learned from the first HEARTBEAT.
        heartbeat_hz: our HEARTBEAT rate (MAV_TYPE_ONBOARD_CONTROLLER), 0 = off.
        timesync_hz: TIMESYNC request rate, 0 = off.
    """

    def __init__(self, connection: MavlinkConnection, *, profile: pf.AutopilotProfile | None = None,
                 target_system: int | None = None, target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
                 heartbeat_hz: float = 1.0, timesync_hz: float = 1.0) -> None:
        self.conn = connection
        self.profile = profile
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_hz = heartbeat_hz
        self.timesync_hz = timesync_hz
        self.decoder = msgs.MessageDecoder()
        self.events = EventDecoder()  # PX4's EVENT messages: logged by name, counted (``events.summary()``)
        self.timesync = TimesyncEstimator()
        self._dialect = mavlink_dialect()
        self._lock = threading.Condition()
        self._tel = VehicleTelemetry()
        self._hb_time = -math.inf
        self._pos_time = -math.inf
        self._att_time = -math.inf
        self._last_heartbeat: msgs.Heartbeat | None = None
        self._acks: dict[int, tuple[int, msgs.CommandAck]] = {}
        self._ack_seq = 0
        self._received: dict[str, tuple[float, Any]] = {}
        self._listeners: list[Callable[[Any], None]] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cmd_lock = threading.Lock()
        self.n_setpoints_sent = 0
        self.n_setpoints_rejected = 0
        self.n_setpoints_held = 0  # not sent while an ArduCopter takeoff runs (profile.setpoints_end_takeoff)
        self.n_stream_requests = 0
        self._takeoff_gate: tuple[float, float] | None = None  # (monotonic start, target z ENU) of a takeoff
        self._stream_req_s: dict[str, float] = {}
        self._stream_rx_mark: dict[str, tuple[int, float]] = {}
        self._stream_tries: dict[str, int] = {}
        self._rx_counts: dict[str, int] = {}
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Commander:
        if self._threads:
            return self
        self._stop.clear()
        for target, name in ((self._reader, "mavlink-reader"), (self._ticker, "mavlink-ticker")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self, *, close_connection: bool = True) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self._threads.clear()
        if close_connection:
            self.conn.close()

    def __enter__(self) -> Commander:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_listener(self, fn: Callable[[Any], None]) -> None:
        """``fn(typed_message)`` is called from the reader thread for every decoded message."""
        self._listeners.append(fn)

    # ------------------------------------------------------------------ state
    def telemetry(self) -> VehicleTelemetry:
        """Snapshot of the latest telemetry (ages computed now)."""
        now = time.monotonic()
        with self._lock:
            return replace(self._tel, heartbeat_age_s=now - self._hb_time, position_age_s=now - self._pos_time,
                           attitude_age_s=now - self._att_time, n_rejected=self.decoder.n_rejected)

    def last_message(self, mtype: str) -> tuple[float, Any] | None:
        """``(monotonic arrival time, typed message)`` of the latest accepted message of that type."""
        with self._lock:
            return self._received.get(mtype)

    def wait_heartbeat(self, timeout_s: float = 5.0) -> msgs.Heartbeat:
        """Block until an autopilot HEARTBEAT has arrived (returns it) or raise LinkTimeoutError."""
        self.start()
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._last_heartbeat is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeoutError(f"no autopilot HEARTBEAT on {self.conn.url} within {timeout_s} s")
                self._lock.wait(min(left, 0.1))
            return self._last_heartbeat

    def wait_for(self, predicate: Callable[[VehicleTelemetry], bool], timeout_s: float,
                 what: str = "condition") -> VehicleTelemetry:
        """Poll telemetry until ``predicate(tel)`` holds; raise LinkTimeoutError naming ``what``."""
        deadline = time.monotonic() + timeout_s
        while True:
            tel = self.telemetry()
            if predicate(tel):
                return tel
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkTimeoutError(f"{what}: not reached within {timeout_s} s (mode {tel.mode.name}, "
                                       f"armed {tel.armed}, landed {tel.landed_state.name}, pos {tel.pos_enu_m})")
            with self._lock:
                self._lock.wait(min(left, 0.05))

    # ------------------------------------------------------------------ commands
    def command_long(self, command: int, params: tuple[float, ...] = (), *, timeout_s: float = 1.0,
                     retries: int = 3, settle_s: float = 0.0) -> CommandResult:
        """COMMAND_LONG with retransmission (confirmation counter) until a COMMAND_ACK for ``command``.

        IN_PROGRESS acks extend the wait. ``settle_s`` > 0: after the first final ack, wait that long for later acks
        of the same command and take the last one (PX4's two acks per mode change). Raises LinkTimeoutError if no
        final ack arrives."""
        self._require_target()
        p = list(params) + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"command_long: at most 7 params, got {len(params)}")
        with self._cmd_lock:
            for attempt in range(retries + 1):
                with self._lock:
                    seq0 = self._acks.get(command, (0, None))[0]
                self.conn.send("command_long", self.target_system, self.target_component, command, attempt, *p)
                deadline = time.monotonic() + timeout_s
                with self._lock:
                    while True:
                        seq, ack = self._acks.get(command, (0, None))
                        if seq > seq0 and ack is not None:
                            if ack.result == MavResult.IN_PROGRESS:
                                seq0 = seq
                                deadline = time.monotonic() + timeout_s
                            else:
                                return self._settled(CommandResult(command, ack.result, attempt + 1), seq, settle_s)
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._lock.wait(min(left, 0.05))
                logger.info("command %d: no ack (attempt %d/%d)", command, attempt + 1, retries + 1)
        raise LinkTimeoutError(f"command {command}: no COMMAND_ACK after {retries + 1} attempts of {timeout_s} s")

    def _settled(self, first: CommandResult, seq: int, settle_s: float) -> CommandResult:
        """The last final ack of ``first.command`` within ``settle_s`` after ``first`` (with the lock held)."""
        deadline, last = time.monotonic() + settle_s, first
        while (left := deadline - time.monotonic()) > 0:
            self._lock.wait(min(left, 0.02))
            seq2, ack = self._acks.get(first.command, (0, None))
            if seq2 > seq and ack is not None and ack.result != MavResult.IN_PROGRESS:
                seq, last = seq2, CommandResult(first.command, ack.result, first.attempts)
        if last.result != first.result:
            logger.warning("command %d: first ack %s, then %s: taking the last", first.command, first.result_name,
                           last.result_name)
        return last

    def arm(self, *, timeout_s: float = 1.0) -> CommandResult:
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=timeout_s)

    def disarm(self, *, force: bool = False, timeout_s: float = 1.0) -> CommandResult:
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, FORCE_DISARM_MAGIC if force else 0.0),
                                 timeout_s=timeout_s)

    def set_mode(self, mode: pf.FlightMode, *, timeout_s: float = 1.0) -> CommandResult:
        """MAV_CMD_DO_SET_MODE with the profile's encoding (PX4 main/sub mode, ArduPilot mode number); the result is
        the last ack within ``MODE_ACK_SETTLE_S`` (PX4 sends ACCEPTED first and its verdict after it)."""
        profile = self._require_profile()
        cmd = profile.set_mode_command(mode)
        return self.command_long(cmd.command, cmd.params, timeout_s=timeout_s, settle_s=MODE_ACK_SETTLE_S)

    def takeoff(self, altitude_rel_m: float = 2.5, *, timeout_s: float = 1.0) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_rel_m`` above home (PX4: AMSL from HOME_POSITION if known)."""
        if not (math.isfinite(altitude_rel_m) and 0.1 <= altitude_rel_m <= 500.0):
            raise ValueError(f"takeoff: altitude_rel_m {altitude_rel_m}, expected 0.1..500")
        profile = self._require_profile()
        tel = self.telemetry()
        home = tel.home_altitude_amsl_m
        params = profile.takeoff_params(altitude_rel_m, home if math.isfinite(home) else None)
        if profile.setpoints_end_takeoff:
            # hold setpoints from before the command goes out: one sent between the command and its ack would
            # already end the takeoff on the autopilot
            z0 = float(tel.pos_enu_m[2]) if math.isfinite(float(tel.pos_enu_m[2])) else 0.0
            with self._lock:
                self._takeoff_gate = (time.monotonic(), z0 + float(altitude_rel_m))
        result = None
        try:
            result = self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, params, timeout_s=timeout_s)
        finally:
            if profile.setpoints_end_takeoff:
                with self._lock:
                    if result is None or not result.accepted:
                        self._takeoff_gate = None
                    else:
                        self._takeoff_gate = (time.monotonic(), self._takeoff_gate[1]) if self._takeoff_gate else None
                if result is not None and result.accepted:
                    logger.info("%s takeoff accepted: setpoints held until the autopilot reports the takeoff "
                                "complete", profile.name)
        return result

    def setpoints_held(self) -> bool:
        """True while setpoints are held back so they cannot end a running takeoff (ArduCopter profile).

        The hold ends when the autopilot reports IN_AIR (takeoff complete), or, without EXTENDED_SYS_STATE, at
        the takeoff altitude; or when the vehicle disarms or leaves the offboard mode, at the latest after
        ``TAKEOFF_HOLD_MAX_S``."""
        with self._lock:
            gate = self._takeoff_gate
            if gate is None:
                return False
            tel = self._tel
            t0, z_target = gate
            age = time.monotonic() - t0
            profile = self.profile
            done = (tel.landed_state == pf.LandedState.IN_AIR
                    or (tel.landed_state == pf.LandedState.UNDEFINED and float(tel.pos_enu_m[2]) >= z_target - 0.15)
                    or age > TAKEOFF_HOLD_MAX_S
                    or (age > 1.0 and (not tel.armed or (profile is not None and tel.mode != profile.offboard_mode))))
            if done:
                self._takeoff_gate = None
                logger.info("takeoff hold over after %.1f s (landed state %s, mode %s, armed %s): sending setpoints",
                            age, tel.landed_state.name, tel.mode.name, tel.armed)
            return not done

    def land(self, *, timeout_s: float = 1.0) -> CommandResult:
        """MAV_CMD_NAV_LAND at the current position."""
        return self.command_long(mavlink.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan),
                                 timeout_s=timeout_s)

    def hold(self, *, timeout_s: float = 1.0) -> CommandResult:
        return self.set_mode(pf.FlightMode.HOLD, timeout_s=timeout_s)

    def set_message_interval(self, message: str | int, rate_hz: float, *, timeout_s: float = 1.0) -> CommandResult:
        """MAV_CMD_SET_MESSAGE_INTERVAL; ``rate_hz`` 0 = disable, < 0 = the autopilot's default."""
        msg_id = self._message_id(message)
        interval_us = -1.0 if rate_hz == 0 else (0.0 if rate_hz < 0 else 1e6 / float(rate_hz))
        return self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us),
                                 timeout_s=timeout_s)

    def request_message(self, message: str | int, *, timeout_s: float = 1.0, retries: int = 3) -> CommandResult:
        """MAV_CMD_REQUEST_MESSAGE (the message itself arrives separately; see ``last_message``); ``retries`` as in
        :meth:`command_long`."""
        return self.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, (float(self._message_id(message)),),
                                 timeout_s=timeout_s, retries=retries)

    # ------------------------------------------------------------------ setpoints
    def send_trajectory_setpoint(self, sp: TrajectorySetpoint) -> msgs.PositionTargetNed:
        """SET_POSITION_TARGET_LOCAL_NED from an ENU setpoint (NaN fields -> type_mask ignore bits).

        Never blocks. Raises MessageRejectedError (and counts it) for a setpoint that cannot be sent, and
        LinkTimeoutError before the first autopilot HEARTBEAT."""
        self._require_target(wait_s=0.0)
        try:
            t = msgs.position_target_from_setpoint(sp)
        except msgs.MessageRejectedError:
            self.n_setpoints_rejected += 1
            raise
        if self.setpoints_held():
            self.n_setpoints_held += 1
            return t
        self.conn.send("set_position_target_local_ned", self._time_boot_ms(), self.target_system,
                       self.target_component, t.coordinate_frame, t.type_mask, t.x, t.y, t.z, t.vx, t.vy, t.vz,
                       t.afx, t.afy, t.afz, t.yaw, t.yaw_rate)
        self.n_setpoints_sent += 1
        return t

    def send_attitude_target(self, quat_wxyz: Any, thrust: float, omega_flu_radps: Any = None) -> None:
        """SET_ATTITUDE_TARGET: ENU/FLU attitude, normalised thrust 0..1 (PX4), optional body rates. Never blocks."""
        self._require_target(wait_s=0.0)
        f = msgs.attitude_target_fields(quat_wxyz, thrust, omega_flu_radps)
        if self.setpoints_held():
            self.n_setpoints_held += 1
            return
        self.conn.send("set_attitude_target", self._time_boot_ms(), self.target_system, self.target_component,
                       f["type_mask"], f["q"], f["body_roll_rate"], f["body_pitch_rate"], f["body_yaw_rate"],
                       f["thrust"])
        self.n_setpoints_sent += 1

    # ------------------------------------------------------------------ internals
    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _message_id(self, message: str | int) -> int:
        if isinstance(message, int):
            return message
        cls = getattr(self._dialect, f"MAVLink_{message.lower()}_message", None)
        if cls is None:
            raise ValueError(f"unknown MAVLink message name {message!r}")
        return int(cls.id)

    def _require_target(self, wait_s: float = 5.0) -> None:
        if self.target_system is None:
            self.wait_heartbeat(timeout_s=wait_s)

    def _require_profile(self) -> pf.AutopilotProfile:
        self._require_target()
        if self.profile is None:
            raise RuntimeError("commander: no autopilot profile (heartbeat autopilot type unknown)")
        return self.profile

    def _is_autopilot(self, m: Any) -> bool:
        src_sys, src_comp = ev_source(m)  # (pymavlink's UNKNOWN_<id> messages carry no parsed header)
        if self.target_system is not None:
            return src_sys == self.target_system and src_comp == self.target_component
        return src_comp == self.target_component

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.conn.recv(timeout_s=0.1)
            except Exception:  # noqa: BLE001 - never let the reader die on a bad packet
                if self._stop.is_set() or self.conn.closed:
                    return
                logger.exception("mavlink reader: receive failed")
                time.sleep(0.05)
                continue
            if m is None:
                continue
            try:
                self._handle(m)
            except Exception:  # noqa: BLE001
                logger.exception("mavlink reader: handling %s failed", m.get_type())

    def _handle(self, m: Any) -> None:
        mtype = m.get_type()
        if not self._is_autopilot(m):
            return
        if mtype == "HEARTBEAT" and int(m.type) in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            return
        # PX4's EVENT is not in pymavlink's dialect: unpacked, logged and counted by events.py
        typed = self.events.handle_unknown(m) if mtype == f"UNKNOWN_{MSGID_EVENT}" else self.decoder.decode(m)
        if typed is None:
            return
        now = time.monotonic()
        with self._lock:
            self._received[mtype] = (now, typed)
            self._rx_counts[mtype] = self._rx_counts.get(mtype, 0) + 1
            tel = self._tel
            if isinstance(typed, msgs.Heartbeat):
                if self.target_system is None:
                    self.target_system = typed.system_id
                    logger.info("autopilot found: system %d autopilot type %d", typed.system_id, typed.autopilot)
                if self.profile is None:
                    try:
                        self.profile = pf.profile_for(typed.autopilot)
                    except pf.ModeError:
                        self.profile = pf.PX4Profile()
                        logger.warning("unknown autopilot type %d, assuming PX4", typed.autopilot)
                self._last_heartbeat = typed
                self._hb_time = now
                tel = replace(tel, armed=typed.armed, custom_mode=typed.custom_mode, base_mode=typed.base_mode,
                              system_status=typed.system_status,
                              mode=self.profile.decode_mode(typed.custom_mode, typed.base_mode))
            elif isinstance(typed, msgs.LocalPosition):
                self._pos_time = now
                tel = replace(tel, stamp_s=now, t_boot_s=typed.t_boot_s, pos_enu_m=typed.pos_enu_m,
                              vel_enu_mps=typed.vel_enu_mps)
            elif isinstance(typed, msgs.Attitude):
                self._att_time = now
                tel = replace(tel, stamp_s=now, quat_wxyz=typed.quat_wxyz, omega_flu_radps=typed.omega_flu_radps)
            elif isinstance(typed, msgs.Odometry):
                self._pos_time = self._att_time = now
                tel = replace(tel, stamp_s=now, t_boot_s=typed.t_usec * 1e-6, pos_enu_m=typed.pos_enu_m,
                              vel_enu_mps=typed.vel_enu_mps, quat_wxyz=typed.quat_wxyz,
                              omega_flu_radps=typed.omega_flu_radps, pos_sigma_enu_m=typed.pos_sigma_enu_m)
            elif isinstance(typed, msgs.ExtendedSysState):
                tel = replace(tel, landed_state=typed.landed_state)
            elif isinstance(typed, msgs.HomePosition):
                tel = replace(tel, home_enu_m=typed.pos_enu_m, home_altitude_amsl_m=typed.altitude_amsl_m)
            elif isinstance(typed, msgs.SysStatus):
                tel = replace(tel, battery_remaining_pct=typed.battery_remaining_pct)
            elif isinstance(typed, msgs.CommandAck):
                self._ack_seq += 1
                self._acks[typed.command] = (self._ack_seq, typed)
            elif isinstance(typed, msgs.Timesync):
                self._on_timesync(typed)
            elif isinstance(typed, msgs.StatusText):
                logger.info("autopilot: %s", typed.text)
            self._tel = tel
            self._lock.notify_all()
        for fn in list(self._listeners):
            try:
                fn(typed)
            except Exception:  # noqa: BLE001
                logger.exception("telemetry listener failed")

    def _on_timesync(self, ts: msgs.Timesync) -> None:
        if ts.tc1_ns == 0:
            # the autopilot asks for our time; answer (outside the lock is not needed: send is thread-safe)
            self.conn.send("timesync", monotonic_ns(), ts.ts1_ns)
        else:
            self.timesync.handle_response(ts.tc1_ns, ts.ts1_ns)

    def _keep_streams(self, now: float) -> None:
        """Ask (MAV_CMD_SET_MESSAGE_INTERVAL, not waiting for the ack) for each of the profile's
        ``stream_requests`` once the autopilot has been heard, and again every ``STREAM_REQUEST_RETRY_S`` while
        one arrives at less than 60 % of the requested rate (a lost request, an autopilot reboot)."""
        profile = self.profile
        if profile is None or not profile.stream_requests or self.target_system is None:
            return
        if now - self._hb_time > 2.0:  # nothing heard yet (a udpin link has no peer to send to) or link lost
            return
        for name, rate_hz in profile.stream_requests:
            last_req = self._stream_req_s.get(name, -math.inf)
            if now - last_req < STREAM_REQUEST_RETRY_S:
                continue
            with self._lock:
                n_rx = self._rx_counts.get(name, 0)
            n0, t0 = self._stream_rx_mark.get(name, (0, -math.inf))
            self._stream_rx_mark[name] = (n_rx, now)
            if math.isfinite(t0) and (n_rx - n0) / (now - t0) >= 0.6 * rate_hz:
                self._stream_tries[name] = 0
                continue  # arriving at (about) the requested rate
            if self._stream_tries.get(name, 0) >= STREAM_REQUEST_MAX_TRIES and math.isfinite(t0) and n_rx > n0:
                continue  # arriving, slower than asked: the autopilot caps it; stop asking
            self._stream_tries[name] = self._stream_tries.get(name, 0) + 1
            self._stream_req_s[name] = now
            self.n_stream_requests += 1
            logger.info("requesting %s at %g Hz (MAV_CMD_SET_MESSAGE_INTERVAL)", name, rate_hz)
            self.conn.send("command_long", self.target_system, self.target_component,
                           mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(self._message_id(name)), 1e6 / rate_hz,
                           0.0, 0.0, 0.0, 0.0, 0.0)

    def _ticker(self) -> None:
        next_hb = next_ts = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if self.heartbeat_hz > 0 and now >= next_hb:
                    self.conn.send("heartbeat", mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                   0, 0, mavlink.MAV_STATE_ACTIVE)
                    next_hb = now + 1.0 / self.heartbeat_hz
                if self.timesync_hz > 0 and now >= next_ts and self.target_system is not None:
                    self.conn.send("timesync", 0, self.timesync.request_ts1())
                    next_ts = now + 1.0 / self.timesync_hz
                self._keep_streams(now)
            except Exception:  # noqa: BLE001
                if self.conn.closed:
                    return
                logger.exception("mavlink ticker failed")
            self._stop.wait(0.05)

"""A small pymavlink client for PX4's API link (loopback), for measuring PX4 and flying it in tests.

:class:`Px4ApiLink` binds ``127.0.0.1:14540`` (where PX4's onboard/API link sends) and sends to
``127.0.0.1:14580``. A receive thread records every message's arrival (``time.monotonic()``), the
heartbeats, landed-state changes, COMMAND_ACKs, the estimate (LOCAL_POSITION_NED, ODOMETRY), STATUSTEXT
and PX4's EVENT messages (msgid 410, not in pymavlink's dialect: parsed from the raw payload, the id and
arguments kept undecoded). Sending reproduces what MAVSDK does: a 1 Hz GCS heartbeat, COMMAND_LONG with
an ACK wait, and :meth:`Px4ApiLink.set_position_ned` which sends the setpoint at once and then repeats the
latest one at 20 Hz (MAVSDK's offboard plugin), all in PX4's NED frame.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from flightstack.link.events import EventFrame

logger = logging.getLogger(__name__)

__all__ = ["CommandAck", "EventMessage", "Px4ApiLink", "px4_mode_name"]

HOST = "127.0.0.1"
MSGID_EVENT = 410
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_LAND = 21
MAV_FRAME_LOCAL_NED = 1
TYPE_MASK_POSITION_YAW = 8 | 16 | 32 | 64 | 128 | 256 | 2048  # use x, y, z and yaw only
TYPE_MASK_VELOCITY_YAW = 1 | 2 | 4 | 64 | 128 | 256 | 2048  # use vx, vy, vz and yaw only
SETPOINT_RATE_HZ = 20.0  # MAVSDK's offboard resend rate

PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                9: "PRECLAND", 10: "VTOL_TAKEOFF"}
MODE_MAIN_SUB = {"OFFBOARD": (6, 0), "AUTO.LOITER": (4, 3), "AUTO.LAND": (4, 6), "POSCTL": (3, 0)}
LANDED_STATE = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}


def px4_mode_name(custom_mode: int) -> str:
    """PX4's custom_mode (main mode in byte 2, sub mode in byte 3) as ``MAIN`` or ``AUTO.SUB``."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = PX4_MAIN.get(main, f"MAIN{main}")
    if main == 4:
        name += "." + PX4_AUTO_SUB.get(sub, f"SUB{sub}")
    return name


@dataclass(frozen=True)
class EventMessage:
    """One EVENT (MAVLink 410) as received: the raw id and arguments, not decoded."""

    t_mono: float
    id: int
    event_time_boot_ms: int
    sequence: int
    destination_component: int
    destination_system: int
    log_levels: int
    arguments: bytes

    @classmethod
    def from_payload(cls, t_mono: float, payload: bytes) -> EventMessage:
        f = EventFrame.from_payload(payload)  # the onboard link's decoding (zero-padded, as MAVLink 2 trims)
        return cls(t_mono, f.id, f.event_time_boot_ms, f.sequence, f.destination_component, f.destination_system,
                   f.log_levels, f.arguments)

    def as_dict(self) -> dict[str, Any]:
        return {"t_mono": self.t_mono, "id": self.id, "id_hex": f"0x{self.id:08x}",
                "event_time_boot_ms": self.event_time_boot_ms, "sequence": self.sequence,
                "log_levels": self.log_levels, "arguments_hex": self.arguments.rstrip(b"\0").hex()}


@dataclass(frozen=True)
class CommandAck:
    """The COMMAND_ACKs one COMMAND_LONG got: ``results`` / ``times`` (monotonic) in arrival order."""

    command: int
    t_send: float
    results: list[int]
    times: list[float]

    @property
    def result(self) -> int | None:
        """The last (definitive) result; None without an ACK."""
        return self.results[-1] if self.results else None

    @property
    def first(self) -> int | None:
        """The first result (what a client that takes the first ACK, as MAVSDK does, sees)."""
        return self.results[0] if self.results else None

    @property
    def t_ack(self) -> float | None:
        """Arrival of the first ACK."""
        return self.times[0] if self.times else None


@dataclass
class _Record:
    times: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    heartbeats: list[tuple[float, int, int, int]] = field(default_factory=list)  # t, base, custom, status
    landed: list[tuple[float, int]] = field(default_factory=list)  # changes only
    acks: list[tuple[float, int, int, int, int, int, int]] = field(default_factory=list)  # t, cmd, result, src
    # system, src component, target system, target component
    local_position: list[tuple[float, ...]] = field(default_factory=list)  # t, time_boot_ms, x..vz
    odometry: list[tuple[float, ...]] = field(default_factory=list)  # t, time_usec, frame, child, x..z, q, v
    attitude_q: list[tuple[float, ...]] = field(default_factory=list)  # t, time_boot_ms, q
    statustext: list[tuple[float, int, str]] = field(default_factory=list)
    events: list[EventMessage] = field(default_factory=list)
    sent_setpoints: list[float] = field(default_factory=list)
    params: dict[str, float] = field(default_factory=dict)  # PARAM_VALUE (as float; PX4 floats only)


class _Writer:
    def __init__(self, sock: socket.socket, peer: tuple[str, int]) -> None:
        self.sock, self.peer = sock, peer

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.peer)


class Px4ApiLink:
    """Client on PX4's API link; ``with Px4ApiLink() as link:`` (see the module docstring)."""

    def __init__(self, *, listen_port: int = 14540, px4_port: int = 14580, system_id: int = 245,
                 component_id: int = 190, heartbeat: bool = True) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((HOST, int(listen_port)))
        self._sock.settimeout(0.1)
        self._tx_lock = threading.Lock()
        self.mav = mavlink2.MAVLink(_Writer(self._sock, (HOST, int(px4_port))), srcSystem=system_id,
                                    srcComponent=component_id)
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True
        self.rec = _Record()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        # (type mask, (n, e, d) in m or m/s, yaw in rad) repeated at 20 Hz
        self._setpoint: tuple[int, tuple[float, float, float], float] | None = None
        self._sp_thread: threading.Thread | None = None
        self._sp_stop = threading.Event()
        self.t0 = time.monotonic()
        self._threads = [threading.Thread(target=self._recv_loop, name="px4-api-rx", daemon=True)]
        if heartbeat:
            self._threads.append(threading.Thread(target=self._heartbeat_loop, name="px4-api-hb", daemon=True))
        for t in self._threads:
            t.start()

    def __enter__(self) -> Px4ApiLink:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self.stop_setpoints()
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._sock.close()

    # ------------------------------------------------------------------ receive
    def _recv_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                break
            t = time.monotonic()
            try:
                msgs = self._rx.parse_buffer(data) or []
            except mavlink2.MAVError as exc:
                logger.debug("bad packet: %s", exc)
                continue
            with self._cond:
                for m in msgs:
                    self._on_message(t, m)
                self._cond.notify_all()

    def _on_message(self, t: float, m: Any) -> None:
        mtype = m.get_type()
        r = self.rec
        if mtype == f"UNKNOWN_{MSGID_EVENT}":
            buf = bytes(m.data)
            mlen = buf[1]
            r.events.append(EventMessage.from_payload(t, buf[10:10 + mlen]))
            r.times["EVENT"].append(t)
            return
        r.times[mtype].append(t)
        if mtype == "HEARTBEAT":
            if m.autopilot == mavlink2.MAV_AUTOPILOT_PX4:
                r.heartbeats.append((t, m.base_mode, m.custom_mode, m.system_status))
        elif mtype == "EXTENDED_SYS_STATE":
            if not r.landed or r.landed[-1][1] != m.landed_state:
                r.landed.append((t, m.landed_state))
        elif mtype == "COMMAND_ACK":
            r.acks.append((t, m.command, m.result, m.get_srcSystem(), m.get_srcComponent(),
                           getattr(m, 'target_system', 0), getattr(m, 'target_component', 0)))
        elif mtype == "LOCAL_POSITION_NED":
            r.local_position.append((t, m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif mtype == "ODOMETRY":
            r.odometry.append((t, m.time_usec, m.frame_id, m.child_frame_id, m.x, m.y, m.z, *m.q, m.vx, m.vy,
                               m.vz))
        elif mtype == "ATTITUDE_QUATERNION":
            r.attitude_q.append((t, m.time_boot_ms, m.q1, m.q2, m.q3, m.q4))
        elif mtype == "PARAM_VALUE":
            pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
            r.params[pid.rstrip("\0")] = float(m.param_value)
        elif mtype == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
            r.statustext.append((t, m.severity, text.rstrip("\0")))
            logger.info("PX4 STATUSTEXT %d: %s", m.severity, text)

    def wait_for(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``pred()`` (evaluated under the receive lock) holds; False after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    # state from the latest heartbeat / landed state
    def armed(self) -> bool | None:
        hb = self.rec.heartbeats
        return bool(hb[-1][1] & MAV_MODE_FLAG_SAFETY_ARMED) if hb else None

    def mode(self) -> str | None:
        hb = self.rec.heartbeats
        return px4_mode_name(hb[-1][2]) if hb else None

    def landed_state(self) -> str | None:
        ls = self.rec.landed
        return LANDED_STATE.get(ls[-1][1], str(ls[-1][1])) if ls else None

    def local_position_ned(self) -> tuple[float, float, float] | None:
        lp = self.rec.local_position
        return (lp[-1][2], lp[-1][3], lp[-1][4]) if lp else None

    # ------------------------------------------------------------------ send
    def _send(self, msg: Any) -> None:
        with self._tx_lock:
            self.mav.send(msg)

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(1.0):
            self._send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 mavlink2.MAV_STATE_ACTIVE))

    def command_long(self, command: int, *params: float, timeout_s: float = 1.5, linger_s: float = 0.2,
                     target: tuple[int, int] = (1, 1)) -> CommandAck:
        """Send COMMAND_LONG; wait for the first COMMAND_ACK (``timeout_s``), then ``linger_s`` more for
        further ACKs of the same command (PX4 answers DO_SET_MODE twice: the MAVLink receiver's ACCEPTED at
        once, then commander's real result)."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        n_before = len(self.rec.acks)
        t_send = time.monotonic()
        self._send(self.mav.command_long_encode(target[0], target[1], int(command), 0, *p[:7]))

        def acks() -> list[tuple[float, ...]]:
            return [a for a in self.rec.acks[n_before:] if a[1] == command]

        if not self.wait_for(lambda: bool(acks()), timeout_s):
            logger.warning("no COMMAND_ACK for command %d within %.1f s", command, timeout_s)
            return CommandAck(command, t_send, [], [])
        time.sleep(linger_s)
        with self._cond:
            got = acks()
        return CommandAck(command, t_send, [int(a[2]) for a in got], [float(a[0]) for a in got])

    def param_float(self, name: str, *, timeout_s: float = 2.0) -> float | None:
        """Read a float parameter (PARAM_REQUEST_READ -> PARAM_VALUE); None without an answer."""
        self.rec.params.pop(name, None)
        self._send(self.mav.param_request_read_encode(1, 1, name.encode(), -1))
        self.wait_for(lambda: name in self.rec.params, timeout_s)
        return self.rec.params.get(name)

    def set_mode(self, mode: str, *, timeout_s: float = 1.5) -> CommandAck:
        main, sub = MODE_MAIN_SUB[mode]
        return self.command_long(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                                 timeout_s=timeout_s)

    def arm(self, arm: bool = True, *, timeout_s: float = 1.5) -> CommandAck:
        return self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0, timeout_s=timeout_s)

    def land(self, *, timeout_s: float = 1.5) -> CommandAck:
        return self.command_long(MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan,
                                 timeout_s=timeout_s)

    def send_setpoint_ned(self, n_m: float, e_m: float, d_m: float, yaw_rad: float) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (position + yaw, PX4's local NED frame)."""
        self._send_target(TYPE_MASK_POSITION_YAW, (n_m, e_m, d_m), yaw_rad)

    def send_velocity_ned(self, vn_mps: float, ve_mps: float, vd_mps: float, yaw_rad: float) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (velocity + yaw, NED)."""
        self._send_target(TYPE_MASK_VELOCITY_YAW, (vn_mps, ve_mps, vd_mps), yaw_rad)

    def _send_target(self, mask: int, v: tuple[float, float, float], yaw_rad: float) -> None:
        tb = int((time.monotonic() - self.t0) * 1000) & 0xFFFFFFFF
        pos = v if mask == TYPE_MASK_POSITION_YAW else (0.0, 0.0, 0.0)
        vel = v if mask == TYPE_MASK_VELOCITY_YAW else (0.0, 0.0, 0.0)
        self._send(self.mav.set_position_target_local_ned_encode(
            tb, 1, 1, MAV_FRAME_LOCAL_NED, mask, *pos, *vel, 0, 0, 0, yaw_rad, 0))
        self.rec.sent_setpoints.append(time.monotonic())

    def set_position_ned(self, n_m: float, e_m: float, d_m: float, yaw_deg: float = 0.0) -> None:
        """MAVSDK's ``offboard.set_position_ned``: send now, then repeat the latest setpoint at 20 Hz."""
        self._stream(TYPE_MASK_POSITION_YAW, (float(n_m), float(e_m), float(d_m)), math.radians(yaw_deg))

    def set_velocity_ned(self, vn_mps: float, ve_mps: float, vd_mps: float, yaw_deg: float = 0.0) -> None:
        """MAVSDK's ``offboard.set_velocity_ned``: send now, then repeat at 20 Hz."""
        self._stream(TYPE_MASK_VELOCITY_YAW, (float(vn_mps), float(ve_mps), float(vd_mps)), math.radians(yaw_deg))

    def _stream(self, mask: int, v: tuple[float, float, float], yaw_rad: float) -> None:
        self._setpoint = (mask, v, yaw_rad)
        self._send_target(mask, v, yaw_rad)
        if self._sp_thread is None:
            self._sp_stop.clear()
            self._sp_thread = threading.Thread(target=self._setpoint_loop, name="px4-api-sp", daemon=True)
            self._sp_thread.start()

    def _setpoint_loop(self) -> None:
        period = 1.0 / SETPOINT_RATE_HZ
        while not self._sp_stop.wait(period):
            sp = self._setpoint
            if sp is not None:
                self._send_target(*sp)

    def stop_setpoints(self) -> None:
        self._sp_stop.set()
        if self._sp_thread is not None:
            self._sp_thread.join(timeout=1.0)
            self._sp_thread = None
        self._setpoint = None

"""The MAVLink side of a SITL run: a UDP relay between the onboard process and the mock autopilot that drops or
replays traffic on command (link faults), and the pilot's ground station (COMMAND_LONG from system 255)."""

from __future__ import annotations

import contextlib
import select
import socket
import threading
import time

PASS_DURING_FREEZE = {0, 77, 253}  # HEARTBEAT, COMMAND_ACK, STATUSTEXT


def mavlink_msgid(datagram: bytes) -> int | None:
    """Message id of the first MAVLink packet in a datagram (v2 0xFD or v1 0xFE), None if not MAVLink."""
    if len(datagram) >= 10 and datagram[0] == 0xFD:
        return datagram[7] | (datagram[8] << 8) | (datagram[9] << 16)
    if len(datagram) >= 6 and datagram[0] == 0xFE:
        return datagram[5]
    return None


class MavlinkRelay:
    """UDP relay between the onboard process and the autopilot that can drop traffic on command.

    The autopilot sends to ``autopilot_side_port`` (its --send-port); the relay forwards to the onboard's
    ``onboard_port`` from its own ``onboard_side`` socket, and what the onboard sends back goes to the
    autopilot's listen port. Modes per direction: pass, drop, "freeze" (drop all but HEARTBEAT,
    COMMAND_ACK, STATUSTEXT) or "stale" (autopilot -> onboard: each message type is replaced by its last copy
    from before the mode was set, bytes and all: old values, old timestamps).
    """

    def __init__(self, autopilot_port: int, onboard_port: int) -> None:
        self.autopilot_addr = ("127.0.0.1", autopilot_port)
        self.onboard_addr = ("127.0.0.1", onboard_port)
        self.a_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a_sock.bind(("127.0.0.1", 0))
        self.o_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.o_sock.bind(("127.0.0.1", 0))
        self.autopilot_side_port = int(self.a_sock.getsockname()[1])
        self.down = "pass"  # autopilot -> onboard
        self.up = "pass"  # onboard -> autopilot
        self.counts = {"down": 0, "down_dropped": 0, "up": 0, "up_dropped": 0, "down_replayed": 0}
        self._last_down: dict[int, bytes] = {}
        self._stale: dict[int, bytes] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-relay", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.a_sock.close()
        self.o_sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.a_sock, self.o_sock], [], [], 0.05)
            except (OSError, ValueError):
                return
            for s in ready:
                try:
                    data, _addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.a_sock:
                    mode, key, dest, out = self.down, "down", self.onboard_addr, self.o_sock
                else:
                    mode, key, dest, out = self.up, "up", self.autopilot_addr, self.a_sock
                if mode == "drop" or (mode == "freeze" and mavlink_msgid(data) not in PASS_DURING_FREEZE):
                    self.counts[key + "_dropped"] += 1
                    continue
                if key == "down":
                    mid = mavlink_msgid(data)
                    if mode == "stale" and mid is not None and mid not in PASS_DURING_FREEZE:
                        if self._stale is None:
                            self._stale = dict(self._last_down)
                        if mid in self._stale:
                            data = self._stale[mid]
                            self.counts["down_replayed"] += 1
                    elif mode != "stale":
                        self._stale = None
                        if mid is not None:
                            self._last_down[mid] = data
                self.counts[key] += 1
                with contextlib.suppress(OSError):
                    out.sendto(data, dest)


def send_pilot_command(autopilot_port: int, command: int, params: tuple[float, ...]) -> None:
    """A ground station (system 255, as the pilot) sends COMMAND_LONG ``command`` to the autopilot (3 copies)."""
    from flightstack.link.connection import mavlink_dialect

    mav_mod = mavlink_dialect()
    mav = mav_mod.MAVLink(None, srcSystem=255, srcComponent=190)
    p = list(params) + [0.0] * (7 - len(params))
    data = mav_mod.MAVLink_command_long_message(1, 1, command, 0, *p).pack(mav)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(3):
            s.sendto(data, ("127.0.0.1", autopilot_port))
            time.sleep(0.05)


def send_pilot_mode(autopilot_port: int, mode_name: str, autopilot: str = "px4") -> None:
    """A ground station (system 255) asks the autopilot for ``mode_name`` with MAV_CMD_DO_SET_MODE, encoded for
    ``autopilot`` ("px4": main/sub mode, "ardupilot": copter mode number)."""
    from flightstack.link.profiles import FlightMode, profile_for

    cmd = profile_for(autopilot).set_mode_command(FlightMode[mode_name.upper()])
    send_pilot_command(autopilot_port, cmd.command, cmd.params)


def send_pilot_arm(autopilot_port: int) -> None:
    """The pilot arms: MAV_CMD_COMPONENT_ARM_DISARM with param1 = 1."""
    from pymavlink.dialects.v20 import common as mavlink

    send_pilot_command(autopilot_port, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))

"""MAVLink 2 transport: validated connection URLs and a thin, thread-safe wrapper over pymavlink's mavutil.

URLs:
- ``udpin://127.0.0.1:PORT``   bind PORT and answer whoever sends to it (what the onboard side of a PX4
  SITL / mavlink-router link uses: PX4 sends to 14540);
- ``udpout://127.0.0.1:PORT``  send to PORT (from an ephemeral port) and listen for the replies;
- ``serial:///dev/ttyTHS1:921600``  a serial port (needs pyserial).

UDP hosts must be loopback (127.0.0.0/8) unless ``allow_non_loopback=True``; broadcast is never allowed.
``MAVLINK20=1`` is set before pymavlink's mavutil is imported, so we always speak MAVLink 2.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import re
import select
import threading
import time
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink  # enums only; mavutil is imported by mavutil_module

logger = logging.getLogger(__name__)

_URL_RE = re.compile(r"^(?P<scheme>udpin|udpout|serial)://(?P<rest>.+)$")


class LinkUrlError(ValueError):
    """A connection URL that is malformed or not allowed."""


class LinkClosedError(RuntimeError):
    """Operation on a closed connection."""


def mavutil_module() -> Any:
    """pymavlink.mavutil, imported (or re-dialected) for MAVLink 2."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "1.0") != "2.0":
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil


def mavlink_dialect() -> Any:
    """The MAVLink 2 message module (``MAVLink_*_message`` classes, ``MAV_*`` constants)."""
    return mavutil_module().mavlink


@dataclass(frozen=True)
class LinkUrl:
    scheme: str  # "udpin" | "udpout" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def mavutil_device(self) -> str:
        if self.scheme == "serial":
            return self.device
        return f"{self.scheme}:{self.host}:{self.port}"

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme}://{self.host}:{self.port}"


def parse_url(url: str, *, allow_non_loopback: bool = False) -> LinkUrl:
    """Validate and parse a connection URL (see the module docstring)."""
    if not isinstance(url, str):
        raise LinkUrlError(f"connection url: expected a string, got {type(url).__name__}")
    m = _URL_RE.match(url.strip())
    if not m:
        raise LinkUrlError(f"connection url {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT or "
                           "serial:///dev/DEVICE:BAUD")
    scheme, rest = m.group("scheme"), m.group("rest")
    if scheme == "serial":
        dev, sep, baud_s = rest.rpartition(":")
        if not sep or not dev.startswith("/") or not baud_s.isdigit():
            raise LinkUrlError(f"connection url {url!r}: expected serial:///dev/DEVICE:BAUD")
        baud = int(baud_s)
        if baud not in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000,
                        1500000, 2000000, 3000000):
            raise LinkUrlError(f"connection url {url!r}: baud {baud} is not a standard rate")
        return LinkUrl("serial", device=dev, baud=baud)
    host, sep, port_s = rest.rpartition(":")
    if not sep or not port_s.isdigit():
        raise LinkUrlError(f"connection url {url!r}: expected {scheme}://HOST:PORT")
    port = int(port_s)
    if not 1 <= port <= 65535:
        raise LinkUrlError(f"connection url {url!r}: port {port} outside 1..65535")
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise LinkUrlError(f"connection url {url!r}: host {host!r} must be an IPv4 address "
                           "(no names, so nothing leaves loopback by surprise)") from None
    if addr.version != 4:
        raise LinkUrlError(f"connection url {url!r}: only IPv4 is supported")
    if addr.is_multicast or host.endswith(".255") or addr == ipaddress.ip_address("255.255.255.255"):
        raise LinkUrlError(f"connection url {url!r}: broadcast/multicast addresses are not allowed")
    if scheme == "udpout" and addr.is_unspecified:
        raise LinkUrlError(f"connection url {url!r}: cannot send to 0.0.0.0")
    if not addr.is_loopback and not allow_non_loopback:
        raise LinkUrlError(f"connection url {url!r}: host {host} is not loopback (127.0.0.0/8); "
                           "pass allow_non_loopback=True for a real vehicle network")
    return LinkUrl(scheme, host=host, port=port)


class MavlinkConnection:
    """One MAVLink 2 endpoint (pymavlink mavfile). ``send``/``recv`` are safe to call from two threads
    (one reader, any number of writers).

    Args:
        url: see :func:`parse_url`.
        source_system, source_component: our MAVLink ids (default 1 / MAV_COMP_ID_ONBOARD_COMPUTER 191,
            a companion computer on the vehicle's system).
        peer: for ``udpin``, an address to send to before anyone has sent to us (the mock autopilot uses
            this to reach 14540 like PX4 does); replies then also go to every sender.
    """

    def __init__(self, url: str, *, source_system: int = 1,
                 source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, allow_non_loopback: bool = False,
                 peer: tuple[str, int] | None = None) -> None:
        self.url = parse_url(url, allow_non_loopback=allow_non_loopback)
        if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
            raise LinkUrlError(f"source ids: system {source_system} (1..255), component {source_component} (0..255)")
        mavutil = mavutil_module()
        kwargs: dict[str, Any] = {"source_system": source_system, "source_component": source_component,
                                  "autoreconnect": False}
        if self.url.scheme == "serial":
            kwargs["baud"] = self.url.baud
            try:
                import serial  # noqa: F401  (pymavlink's serial transport needs pyserial)
            except ImportError as exc:
                raise LinkUrlError(f"connection url {self.url}: serial links need the pyserial package") from exc
        else:
            kwargs.pop("autoreconnect")
        self._mav = mavutil.mavlink_connection(self.url.mavutil_device(), **kwargs)
        if peer is not None:
            parse_url(f"udpout://{peer[0]}:{peer[1]}", allow_non_loopback=allow_non_loopback)
            if self.url.scheme != "udpin":
                raise LinkUrlError("peer: only meaningful for udpin:// connections")
            self._mav.clients.add((peer[0], int(peer[1])))
            self._mav.clients_last_alive[(peer[0], int(peer[1]))] = time.time()
        self._send_lock = threading.Lock()
        self._recv_lock = threading.Lock()
        self._closed = False
        self.n_sent = 0
        self.n_received = 0
        self.n_bad_data = 0
        logger.info("MAVLink connection %s (sys %d comp %d)", self.url, source_system, source_component)

    @property
    def mav(self) -> Any:
        """pymavlink's MAVLink encoder (``conn.mav.heartbeat_send(...)`` etc.); prefer :meth:`send`."""
        return self._mav.mav

    @property
    def mavfile(self) -> Any:
        return self._mav

    @property
    def local_port(self) -> int:
        """The bound UDP port (useful with udpout, which binds an ephemeral one on first send)."""
        return int(self._mav.port.getsockname()[1]) if self.url.scheme != "serial" else 0

    @property
    def closed(self) -> bool:
        return self._closed

    def send(self, name: str, *args: Any, **kwargs: Any) -> None:
        """Send a message by name: ``send("heartbeat", type, autopilot, ...)`` calls ``mav.heartbeat_send``."""
        if self._closed:
            raise LinkClosedError(f"send {name} on closed connection {self.url}")
        fn = getattr(self._mav.mav, f"{name}_send", None)
        if fn is None:
            raise ValueError(f"send: unknown MAVLink message {name!r}")
        with self._send_lock:
            fn(*args, **kwargs)
            self.n_sent += 1

    def send_message(self, msg: Any) -> None:
        """Send a constructed ``MAVLink_*_message``."""
        if self._closed:
            raise LinkClosedError(f"send on closed connection {self.url}")
        with self._send_lock:
            self._mav.mav.send(msg)
            self.n_sent += 1

    def recv(self, timeout_s: float = 0.1) -> Any | None:
        """Next message (any type, BAD_DATA filtered) or None after ``timeout_s``."""
        if self._closed:
            raise LinkClosedError(f"recv on closed connection {self.url}")
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._recv_lock:
            while True:
                msg = self._mav.recv_msg()
                if msg is not None:
                    if msg.get_type() == "BAD_DATA":
                        self.n_bad_data += 1
                        continue
                    self.n_received += 1
                    return msg
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None
                try:
                    select.select([self._mav.fd], [], [], min(left, 0.05))
                except (OSError, ValueError):
                    if self._closed:
                        return None
                    raise

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(OSError):
                self._mav.close()

    def __enter__(self) -> MavlinkConnection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""systemd ``sd_notify`` over ``NOTIFY_SOCKET`` (a unix datagram socket), without libsystemd.

``Type=notify`` services send ``READY=1`` once started, ``WATCHDOG=1`` at least every ``WatchdogSec``
(systemd passes ``WATCHDOG_USEC``), ``STATUS=...`` lines and ``STOPPING=1``. An address starting with ``@``
is in the Linux abstract namespace. Without ``NOTIFY_SOCKET`` every call is a no-op returning False.
Send errors are logged and counted, never raised: the flight loop must not die on a notify failure.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Mapping

logger = logging.getLogger(__name__)


class SdNotifier:
    """Sends sd_notify datagrams; thread-safe; rate-limits watchdog pings to a quarter of the watchdog interval."""

    def __init__(self, environ: Mapping[str, str] | None = None, *, enabled: bool = True) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "") if enabled else ""
        self._addr: str | bytes | None = None
        if addr:
            if addr.startswith("@"):
                self._addr = "\0" + addr[1:]
            elif addr.startswith("/"):
                self._addr = addr
            else:
                logger.warning("NOTIFY_SOCKET=%r is neither a path nor an abstract address ('@...'): ignored", addr)
        self.watchdog_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec and (not pid or pid == str(os.getpid())):
            try:
                self.watchdog_s = int(usec) / 1e6 if int(usec) > 0 else None
            except ValueError:
                logger.warning("WATCHDOG_USEC=%r is not an integer: watchdog pings off", usec)
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._last_ping = -float("inf")
        self.n_sent = 0
        self.n_errors = 0

    @property
    def enabled(self) -> bool:
        return self._addr is not None

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines in one datagram; True when sent."""
        if self._addr is None:
            return False
        msg = "\n".join(lines).encode()
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(msg, self._addr)
                self.n_sent += 1
                return True
            except OSError as exc:
                self.n_errors += 1
                if self.n_errors <= 3 or self.n_errors % 100 == 0:
                    logger.warning("sd_notify to %r failed (%d so far): %s", self._addr, self.n_errors, exc)
                return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self, *, force: bool = False) -> bool:
        """Ping the watchdog (at most every ``watchdog_s / 4``, or 1 s when unknown, unless ``force``)."""
        if self._addr is None:
            return False
        now = time.monotonic()
        interval = self.watchdog_s / 4 if self.watchdog_s is not None else 1.0
        if not force and now - self._last_ping < interval:
            return False
        self._last_ping = now
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

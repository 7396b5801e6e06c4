"""PX4's own estimate, timed as PX4 sends it, for the harness (perception's frame and the estimate-error record).

The onboard's bus state is stamped when the onboard publishes it, at the end of its loop iteration (after the
planner's solve), so its position is 0.1-0.3 s older than its stamp (more on a starved CPU): at 3 m/s that is
up to 1 m of apparent "estimate error", and a map placed with it is off by as much. This listener takes the
estimate from PX4 directly instead: PX4's GCS link (PX4 sends to 127.0.0.1:14550, listens on 18570), with
LOCAL_POSITION_NED and ATTITUDE_QUATERNION raised to 50 Hz by MAV_CMD_SET_MESSAGE_INTERVAL (sent from here as
a GCS, system 255; no heartbeat, so PX4 counts no GCS connection). Each sample is stamped ``time.time()`` at
reception, as SIH's truth is (both come from the same PX4 process over loopback).
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.link import frames

logger = logging.getLogger(__name__)

RATE_HZ = 50.0
MSG_LOCAL_POSITION_NED = 32
MSG_ATTITUDE_QUATERNION = 31


class Px4Estimate:
    """Receives PX4's estimate on the GCS link in a thread; :meth:`latest` gives the newest pose."""

    def __init__(self, host: str = "127.0.0.1", listen_port: int = 14550, px4_port: int = 18570) -> None:
        self.host, self.listen_port, self.px4_port = host, int(listen_port), int(px4_port)
        self._lock = threading.Lock()
        self._pos: deque[tuple[float, np.ndarray]] = deque(maxlen=200)
        self._quat: deque[tuple[float, np.ndarray]] = deque(maxlen=200)
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.n_pos = 0
        self.n_att = 0

    def start(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.host, self.listen_port))
        s.settimeout(0.2)
        self._sock = s
        self._thread = threading.Thread(target=self._run, name="px4-estimate", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _request_rates(self, mav: Any) -> None:
        assert self._sock is not None
        for msg_id in (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE_QUATERNION):
            buf = mav.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                          1e6 / RATE_HZ, 0, 0, 0, 0, 0).pack(mav)
            try:
                self._sock.sendto(buf, (self.host, self.px4_port))
            except OSError as exc:
                logger.warning("px4 estimate: SET_MESSAGE_INTERVAL not sent: %s", exc)

    def _run(self) -> None:
        parser = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        parser.robust_parsing = True
        assert self._sock is not None
        next_request = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_request:  # until both streams run at rate, then every 5 s (cheap, idempotent)
                self._request_rates(parser)
                next_request = now + (5.0 if self.n_pos > 100 and self.n_att > 100 else 1.0)
            try:
                data = self._sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                break
            t = time.time()
            try:
                msgs = parser.parse_buffer(data) or []
            except mavlink2.MAVError:
                continue
            for m in msgs:
                kind = m.get_type()
                if kind == "LOCAL_POSITION_NED":
                    with self._lock:
                        self._pos.append((t, frames.ned_to_enu(np.array([m.x, m.y, m.z], float))))
                    self.n_pos += 1
                elif kind == "ATTITUDE_QUATERNION":
                    q = frames.quat_ned_frd_to_enu_flu(np.array([m.q1, m.q2, m.q3, m.q4], float))
                    with self._lock:
                        self._quat.append((t, q))
                    self.n_att += 1

    def latest(self, max_age_s: float = 0.5) -> tuple[float, np.ndarray, np.ndarray] | None:
        """``(t, pos_enu_m, quat_wxyz)`` of the newest position and the attitude received nearest to it, or None
        when there is none younger than ``max_age_s``."""
        with self._lock:
            if not self._pos or not self._quat:
                return None
            t, pos = self._pos[-1]
            q = min(self._quat, key=lambda r: abs(r[0] - t))[1]
        if time.time() - t > max_age_s:
            return None
        return t, pos, q

    def counts(self) -> dict[str, int]:
        return {"local_position": self.n_pos, "attitude_quaternion": self.n_att}

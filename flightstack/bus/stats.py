"""Thread-safe counters of accepted and rejected bus messages, with throttled logging."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from flightstack.bus.validate import BusMessageError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Rejection:
    """One rejected message: when (monotonic s), on which key, why."""

    t_mono_s: float
    key: str
    reason: str
    field: str
    message: str


class MessageStats:
    """Counts accepted messages and rejections per reason; logs each rejection (at most one warning
    per reason per ``log_period_s``, the rest at DEBUG) and keeps the last ``keep`` rejections."""

    def __init__(self, name: str = "bus", *, log_period_s: float = 1.0, keep: int = 64,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self._lock = threading.Lock()
        self._accepted = 0
        self._rejected: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._recent: deque[Rejection] = deque(maxlen=keep)
        self._undrained: deque[Rejection] = deque(maxlen=keep)
        self._log_period_s = log_period_s
        self._mono = monotonic

    def accepted(self) -> None:
        with self._lock:
            self._accepted += 1

    def rejected(self, err: BusMessageError, key: str = "") -> Rejection:
        now = self._mono()
        rej = Rejection(now, key, err.reason, err.field, str(err))
        with self._lock:
            self._rejected[err.reason] = self._rejected.get(err.reason, 0) + 1
            count = self._rejected[err.reason]
            self._recent.append(rej)
            self._undrained.append(rej)
            loud = now - self._last_log.get(err.reason, -1e18) >= self._log_period_s
            if loud:
                self._last_log[err.reason] = now
        (log.warning if loud else log.debug)("%s: rejected message on %r (%s, #%d): %s",
                                             self.name, key, err.reason, count, err)
        return rej

    @property
    def n_accepted(self) -> int:
        with self._lock:
            return self._accepted

    @property
    def n_rejected(self) -> int:
        with self._lock:
            return sum(self._rejected.values())

    def rejected_by_reason(self) -> dict[str, int]:
        with self._lock:
            return dict(self._rejected)

    def counts(self) -> dict[str, object]:
        """``{"accepted": n, "rejected": n, "rejected_by_reason": {reason: n}}``."""
        with self._lock:
            return {"accepted": self._accepted, "rejected": sum(self._rejected.values()),
                    "rejected_by_reason": dict(self._rejected)}

    def recent(self) -> list[Rejection]:
        """The last rejections (oldest first)."""
        with self._lock:
            return list(self._recent)

    def drain_rejections(self) -> list[Rejection]:
        """Rejections since the previous call (for event logs); at most ``keep``."""
        with self._lock:
            out = list(self._undrained)
            self._undrained.clear()
            return out

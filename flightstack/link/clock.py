"""TIMESYNC-based estimate of the autopilot clock's offset (MAVLink TIMESYNC protocol, ns).

We send ``TIMESYNC(tc1=0, ts1=local_ns)``; the autopilot answers ``TIMESYNC(tc1=remote_ns, ts1=our ts1)``.
With ``t4`` our receive time: ``rtt = t4 - ts1`` and ``offset = remote_ns - (ts1 + t4) / 2``
(remote = local + offset). Samples whose RTT exceeds ``max_rtt_ns`` (or 3x the running median once
there are a few) are dropped; accepted ones are filtered with an exponential average (PX4 uses the same
idea). The autopilot's own requests (``tc1 == 0``) are answered by :func:`timesync_reply`.
"""

from __future__ import annotations

import logging
import statistics
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

logger = logging.getLogger(__name__)


def monotonic_ns() -> int:
    return time.monotonic_ns()


@dataclass(frozen=True)
class TimesyncSample:
    offset_ns: float
    rtt_ns: int


class TimesyncEstimator:
    """Running estimate of ``offset_ns`` such that ``remote_ns = local_ns + offset_ns``."""

    def __init__(self, *, alpha: float = 0.1, max_rtt_ns: int = 50_000_000, clock: Callable[[], int] = monotonic_ns,
                 warmup: int = 3) -> None:
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha: expected 0 < alpha <= 1, got {alpha}")
        self.alpha = alpha
        self.max_rtt_ns = int(max_rtt_ns)
        self.clock = clock
        self.warmup = warmup
        self.offset_ns: float | None = None
        self.n_accepted = 0
        self.n_rejected = 0
        self._rtts: deque[int] = deque(maxlen=16)

    @property
    def synced(self) -> bool:
        return self.offset_ns is not None and self.n_accepted >= self.warmup

    @property
    def rtt_ns(self) -> float | None:
        return statistics.median(self._rtts) if self._rtts else None

    def request_ts1(self) -> int:
        """The ``ts1`` to put in our TIMESYNC request (``tc1 = 0``)."""
        return self.clock()

    def handle_response(self, tc1_ns: int, ts1_ns: int, now_ns: int | None = None) -> TimesyncSample | None:
        """Feed a TIMESYNC with ``tc1 != 0`` answering one of our requests. Returns the sample if accepted."""
        t4 = self.clock() if now_ns is None else int(now_ns)
        rtt = t4 - int(ts1_ns)
        if tc1_ns <= 0 or rtt < 0 or rtt > self.max_rtt_ns:
            self.n_rejected += 1
            return None
        if len(self._rtts) >= 5 and rtt > 3 * max(statistics.median(self._rtts), 100_000):
            self.n_rejected += 1
            self._rtts.append(rtt)
            return None
        self._rtts.append(rtt)
        offset = float(tc1_ns) - (int(ts1_ns) + t4) / 2.0
        if self.offset_ns is None or self.n_accepted < self.warmup:
            # average the first samples plainly, then filter
            n = self.n_accepted
            self.offset_ns = offset if self.offset_ns is None else (self.offset_ns * n + offset) / (n + 1)
        else:
            self.offset_ns += self.alpha * (offset - self.offset_ns)
        self.n_accepted += 1
        return TimesyncSample(offset, rtt)

    def to_local_ns(self, remote_ns: int) -> float:
        """An autopilot timestamp (ns) on our monotonic clock. Raises RuntimeError before the first sample."""
        if self.offset_ns is None:
            raise RuntimeError("timesync: no offset estimate yet")
        return remote_ns - self.offset_ns

    def to_remote_ns(self, local_ns: int) -> float:
        if self.offset_ns is None:
            raise RuntimeError("timesync: no offset estimate yet")
        return local_ns + self.offset_ns


def timesync_reply(tc1_ns: int, ts1_ns: int, now_ns: int) -> tuple[int, int] | None:
    """Answer to a TIMESYNC request: ``(tc1, ts1) = (now, request ts1)``; None if it is not a request."""
    if tc1_ns != 0:
        return None
    return int(now_ns), int(ts1_ns)

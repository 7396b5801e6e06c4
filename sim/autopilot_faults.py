"""Link faults for the mock autopilot: seeded packet drops, added latency, telemetry freezes, pilot mode changes."""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class FaultConfigError(ValueError):
    """An invalid fault option (the message names it)."""


TELEMETRY_FREEZE_MODES = ("silent", "stale")


@dataclass(frozen=True)
class FaultConfig:
    """Faults injected by the mock autopilot (times are seconds since the autopilot started).

    drop_rate: share of packets dropped, each direction independently (seeded by ``seed``).
    latency_s: added one-way latency on every packet, both directions (``jitter_s``: uniform extra 0..jitter).
    freeze_telemetry: ``(t_start_s, t_end_s)``: telemetry streams stop (``freeze_mode="silent"``) or repeat
        the values and timestamps of the freeze start (``"stale"``); HEARTBEAT keeps flowing.
    pilot_mode_change: ``(t_s, mode_name)``: at t_s the mode changes as a pilot's RC switch would
        (e.g. ``(8.0, "POSCTL")``), whatever the onboard computer wants.
    deny_arm: preflight checks fail: every arm request is denied.
    deny_takeoff: every takeoff command (MAV_CMD_NAV_TAKEOFF) is refused (MAV_RESULT_FAILED, as ArduCopter answers
        a takeoff its checks reject), while arming works.
    """

    drop_rate: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    freeze_telemetry: tuple[float, float] | None = None
    freeze_mode: str = "silent"
    pilot_mode_change: tuple[float, str] | None = None
    deny_arm: bool = False
    deny_takeoff: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.drop_rate) and 0.0 <= self.drop_rate < 1.0):
            raise FaultConfigError(f"drop_rate: {self.drop_rate}, expected 0 <= drop_rate < 1")
        for name in ("latency_s", "jitter_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 10.0):
                raise FaultConfigError(f"{name}: {v}, expected 0..10 s")
        if self.freeze_telemetry is not None:
            a, b = self.freeze_telemetry
            if not (math.isfinite(a) and math.isfinite(b) and 0.0 <= a < b):
                raise FaultConfigError(f"freeze_telemetry: {self.freeze_telemetry}, expected 0 <= start < end")
        if self.freeze_mode not in TELEMETRY_FREEZE_MODES:
            raise FaultConfigError(f"freeze_mode: {self.freeze_mode!r}, expected one of {TELEMETRY_FREEZE_MODES}")
        if self.pilot_mode_change is not None:
            t, mode = self.pilot_mode_change
            if not (math.isfinite(t) and t >= 0.0) or not isinstance(mode, str):
                raise FaultConfigError(f"pilot_mode_change: {self.pilot_mode_change}, expected (t_s >= 0, mode name)")

    def telemetry_frozen(self, t_s: float) -> bool:
        return self.freeze_telemetry is not None and self.freeze_telemetry[0] <= t_s < self.freeze_telemetry[1]


@dataclass
class DelayLine:
    """Seeded drop + latency for one direction: ``push(now, item)``, ``pop_due(now) -> list``."""

    drop_rate: float
    latency_s: float
    jitter_s: float
    rng: np.random.Generator
    n_in: int = 0
    n_dropped: int = 0
    _heap: list[tuple[float, int, Any]] = field(default_factory=list)
    _count: Any = field(default_factory=itertools.count)

    def push(self, now_s: float, item: Any) -> None:
        self.n_in += 1
        if self.drop_rate > 0.0 and self.rng.random() < self.drop_rate:
            self.n_dropped += 1
            return
        delay = self.latency_s + (self.rng.random() * self.jitter_s if self.jitter_s > 0.0 else 0.0)
        heapq.heappush(self._heap, (now_s + delay, next(self._count), item))

    def pop_due(self, now_s: float) -> list[Any]:
        out = []
        while self._heap and self._heap[0][0] <= now_s:
            out.append(heapq.heappop(self._heap)[2])
        return out

    @property
    def passthrough(self) -> bool:
        return self.drop_rate == 0.0 and self.latency_s == 0.0 and self.jitter_s == 0.0

    def __len__(self) -> int:
        return len(self._heap)

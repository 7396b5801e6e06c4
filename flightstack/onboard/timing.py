"""Loop timing bookkeeping: deadline misses, start jitter, solve-time statistics, and the mission clock."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


def summarize(values: list[float] | np.ndarray) -> dict[str, float]:
    """``n, mean, median, p95, max`` of a sample (NaN when empty)."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"n": 0, "mean": math.nan, "median": math.nan, "p95": math.nan, "max": math.nan}
    return {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


@dataclass
class LoopStats:
    """Per-iteration timing of a periodic loop with period ``period_s``.

    A deadline miss is an iteration whose work ended after its slot (scheduled start + period); jitter is
    the actual start minus the scheduled start.
    """

    period_s: float
    n_iterations: int = 0
    n_deadline_misses: int = 0
    n_skipped_slots: int = 0
    jitter_s: list[float] = field(default_factory=list)
    work_s: list[float] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)

    def record(self, scheduled_s: float, started_s: float, ended_s: float) -> bool:
        """Record one iteration; returns True when it missed its deadline."""
        self.n_iterations += 1
        self.jitter_s.append(started_s - scheduled_s)
        self.work_s.append(ended_s - started_s)
        missed = ended_s > scheduled_s + self.period_s
        self.n_deadline_misses += int(missed)
        return missed

    @property
    def miss_fraction(self) -> float:
        return self.n_deadline_misses / self.n_iterations if self.n_iterations else 0.0

    def summary(self) -> dict[str, object]:
        return {
            "period_s": self.period_s,
            "iterations": self.n_iterations,
            "deadline_misses": self.n_deadline_misses,
            "deadline_miss_fraction": self.miss_fraction,
            "skipped_slots": self.n_skipped_slots,
            "jitter_s": summarize(self.jitter_s),
            "work_s": summarize(self.work_s),
            "solve_s": summarize(self.solve_s),
        }


class PeriodicSchedule:
    """Absolute-time schedule: slot k starts at ``t0 + k period``; an overrun skips the missed slots."""

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.period_s = period_s
        self._clock = clock
        self.next_s = clock()

    def wait(self, stop: threading.Event) -> tuple[float, int]:
        """Sleep until the next slot (or ``stop``); returns (scheduled start, slots skipped)."""
        now = self._clock()
        skipped = 0
        if now > self.next_s + self.period_s:
            skipped = int((now - self.next_s) // self.period_s)
            self.next_s += skipped * self.period_s
        delay = self.next_s - now
        if delay > 0:
            stop.wait(delay)
        scheduled = self.next_s
        self.next_s += self.period_s
        return scheduled, skipped


class MissionClock:
    """Mission time (the reference's time axis) that runs only while tracking. Thread-safe."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._t_mission = 0.0
        self._t_wall: float | None = None  # wall time at which _t_mission was valid, None = paused

    @property
    def running(self) -> bool:
        return self._t_wall is not None

    def now(self) -> float:
        with self._lock:
            if self._t_wall is None:
                return self._t_mission
            return self._t_mission + (self._clock() - self._t_wall)

    def at(self, wall_s: float) -> float:
        """Mission time at monotonic time ``wall_s`` (paused clock: the frozen value)."""
        with self._lock:
            if self._t_wall is None:
                return self._t_mission
            return self._t_mission + (wall_s - self._t_wall)

    def start(self, t_mission_s: float | None = None) -> None:
        with self._lock:
            if t_mission_s is not None:
                self._t_mission = float(t_mission_s)
            elif self._t_wall is not None:
                return
            self._t_wall = self._clock()

    def pause(self) -> None:
        with self._lock:
            if self._t_wall is not None:
                self._t_mission += self._clock() - self._t_wall
                self._t_wall = None

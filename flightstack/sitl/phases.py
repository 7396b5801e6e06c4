"""Where a SITL flight is, as it happens: one line per phase of the onboard process (from the status and state it
publishes on ``flightstack/<vehicle>/status|state``), and while it tracks, the distance to the goal every few
seconds.

Lines, in flight order: ``processes up`` (the onboard's first status, the autopilot's truth feed and the
perception's obstacles all heard on the bus), ``armed``, ``takeoff``, ``tracking``, ``tracking: x.x m to the goal,
t s`` (every ``progress_every_s``), ``landing``, ``done``; ``failsafe (<fault>)`` and ``<phase>`` for the others; the
harness adds the ``verdict``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

#: The onboard state machine's phase -> the line announcing it.
PHASE_LINES = {"TAKEOFF": "takeoff", "TRACK": "tracking", "LAND": "landing", "DONE": "done",
               "STREAM_SETPOINTS": "streaming setpoints", "WAIT_LINK": "waiting for the autopilot's link",
               "WAIT_STATE": "waiting for telemetry", "ARM": "arming"}


class PhaseReporter:
    """Polls a :class:`~flightstack.sitl.hub.BusHub` for ``vehicle``'s onboard status and state and says what
    changed through ``say`` (one line each, prefixed ``sitl[<vehicle>]:``). Call :meth:`poll` often (it is cheap);
    :attr:`lines` keeps what was said."""

    def __init__(self, hub: Any, vehicle: str, goal_enu_m: np.ndarray, say: Callable[[str], None], *,
                 progress_every_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.hub = hub
        self.vehicle = vehicle
        self.goal = np.asarray(goal_enu_m, float)
        self.say_fn = say
        self.progress_every_s = float(progress_every_s)
        self.clock = clock
        self.lines: list[str] = []
        self._up = False
        self._armed = False
        self._phase: tuple[str, str] | None = None
        self._track_t0: float | None = None
        self._next_progress = 0.0
        self._n_changes = 0

    def say(self, text: str) -> None:
        line = f"sitl[{self.vehicle}]: {text}"
        self.lines.append(line)
        self.say_fn(line)

    def poll(self) -> None:
        now = self.clock()
        if not self._up:
            seen = self.hub.counts()
            first = self.hub.status_changes(self.vehicle)
            if not (first and seen["truth"] and seen["snapshots"]):
                return
            self._up = True
            self.say(f"processes up (autopilot, perception, onboard on {self.hub.endpoint})")
        changes = self.hub.status_changes(self.vehicle, self._n_changes)
        self._n_changes += len(changes)
        for status in changes:
            if status.armed and not self._armed:
                self._armed = True
                self.say("armed")
            phase = (status.mode, status.failsafe or "")
            if phase == self._phase:
                continue
            self._phase = phase
            if status.mode == "FAILSAFE":
                self.say(f"failsafe ({status.failsafe or 'unknown'})" + (f": {status.text}" if status.text else ""))
            else:
                self.say(PHASE_LINES.get(status.mode, status.mode.lower()))
            if status.mode == "TRACK" and self._track_t0 is None:
                self._track_t0 = now
                self._next_progress = now + self.progress_every_s
        if self._phase and self._phase[0] == "TRACK" and self._track_t0 is not None and now >= self._next_progress:
            self._next_progress = now + self.progress_every_s
            state = self.hub.latest_state(self.vehicle)
            if state is not None:
                d = float(np.linalg.norm(np.asarray(state.pos_enu_m, float) - self.goal))
                self.say(f"tracking: {d:.1f} m to the goal, {now - self._track_t0:.0f} s")

"""The setpoint streamer: a thread that sends the current command at a fixed rate (>= 20 Hz).

The MPC loop hands it a :class:`~flightstack.planners.base.Plan` (sent interpolated in time with
``Plan.setpoint_at(mission_time)``), a fixed hold setpoint, or nothing. A slow solve therefore never
starves the autopilot: the streamer keeps sending the latest plan, which holds its last state at zero
velocity past its horizon. The send function is pluggable (a MAVLink commander in flight, a list in tests);
its exceptions are counted and logged, never raised.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from flightstack.onboard.timing import PeriodicSchedule, summarize
from flightstack.planners.base import Plan, TrajectorySetpoint

logger = logging.getLogger(__name__)

SendFn = Callable[[TrajectorySetpoint], object]


def setpoint_is_finite_position(sp: TrajectorySetpoint) -> bool:
    return all(math.isfinite(x) for x in sp.pos_enu_m)


@dataclass(frozen=True)
class _Command:
    kind: str  # "none" | "hold" | "plan"
    setpoint: TrajectorySetpoint | None = None
    plan: Plan | None = None
    mission_time: Callable[[float], float] | None = None  # monotonic -> plan time


class SetpointStreamer:
    """Sends ``send(setpoint)`` every ``1 / rate_hz`` seconds from its own thread."""

    def __init__(self, send: SendFn, rate_hz: float, *, clock: Callable[[], float] = time.monotonic,
                 name: str = "setpoint-streamer") -> None:
        if not rate_hz > 0:
            raise ValueError(f"SetpointStreamer.rate_hz: {rate_hz!r}, expected > 0")
        self._send = send
        self.rate_hz = float(rate_hz)
        self._clock = clock
        self._cmd = _Command("none")
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.n_sent = 0
        self.n_send_errors = 0
        self.n_bad_setpoints = 0
        self.last_sent: TrajectorySetpoint | None = None
        self.last_sent_s: float | None = None
        self._gaps_s: list[float] = []
        self.max_gap_s = 0.0

    # -- commands from the loop -------------------------------------------------------------------------
    def set_plan(self, plan: Plan, mission_time: Callable[[float], float]) -> None:
        """Stream ``plan`` interpolated at ``mission_time(monotonic_now)``."""
        with self._lock:
            self._cmd = _Command("plan", plan=plan, mission_time=mission_time)

    def set_hold(self, setpoint: TrajectorySetpoint) -> None:
        """Stream a fixed setpoint (hold, takeoff climb target)."""
        with self._lock:
            self._cmd = _Command("hold", setpoint=setpoint)

    def stop_sending(self) -> None:
        """Send nothing (the pilot or the autopilot has control)."""
        with self._lock:
            self._cmd = _Command("none")

    @property
    def mode(self) -> str:
        return self._cmd.kind

    @property
    def sending(self) -> bool:
        return self._cmd.kind != "none"

    def current_setpoint(self, now_s: float | None = None) -> TrajectorySetpoint | None:
        """What would be sent now (None: nothing)."""
        cmd = self._cmd
        now_s = self._clock() if now_s is None else now_s
        if cmd.kind == "hold":
            return cmd.setpoint
        if cmd.kind == "plan" and cmd.plan is not None and cmd.mission_time is not None:
            return cmd.plan.setpoint_at(cmd.mission_time(now_s))
        return None

    # -- thread -----------------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def tick(self) -> bool:
        """Send one setpoint now (what the thread does each period); True when something was sent."""
        now = self._clock()
        try:
            sp = self.current_setpoint(now)
        except Exception as exc:  # a broken plan must not kill the stream
            self.n_bad_setpoints += 1
            logger.warning("setpoint from the current plan failed (%s); holding the last setpoint", exc)
            sp = self.last_sent
        if sp is None:
            return False
        if not setpoint_is_finite_position(sp):
            self.n_bad_setpoints += 1
            if self.n_bad_setpoints <= 3 or self.n_bad_setpoints % 100 == 0:
                logger.warning("non-finite setpoint position %s rejected (%d so far)", sp.pos_enu_m,
                               self.n_bad_setpoints)
            if self.last_sent is None:
                return False
            sp = TrajectorySetpoint.hold(self.last_sent.pos_enu_m, self.last_sent.yaw_rad)
        try:
            self._send(sp)
        except Exception as exc:
            self.n_send_errors += 1
            if self.n_send_errors <= 3 or self.n_send_errors % 100 == 0:
                logger.warning("setpoint send failed (%d so far): %s", self.n_send_errors, exc)
            return False
        if self.last_sent_s is not None:
            gap = now - self.last_sent_s
            self._gaps_s.append(gap)
            self.max_gap_s = max(self.max_gap_s, gap)
        self.last_sent, self.last_sent_s = sp, now
        self.n_sent += 1
        return True

    def _run(self) -> None:
        sched = PeriodicSchedule(1.0 / self.rate_hz, self._clock)
        while not self._stop.is_set():
            sched.wait(self._stop)
            if self._stop.is_set():
                break
            if not self.sending:
                self.last_sent_s = None  # gaps count only while streaming
                continue
            self.tick()

    def summary(self) -> dict[str, object]:
        return {"rate_hz": self.rate_hz, "sent": self.n_sent, "send_errors": self.n_send_errors,
                "bad_setpoints": self.n_bad_setpoints, "max_gap_s": self.max_gap_s,
                "gap_s": summarize(self._gaps_s)}

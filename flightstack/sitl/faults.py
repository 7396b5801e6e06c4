"""The SITL fault mini-language: ``KIND@T[:ARG]``, T in seconds after tracking starts.

``link-loss@T:D`` (no traffic either way for D s), ``setpoint-loss@T:D`` (onboard -> autopilot dropped),
``telemetry-freeze@T:D`` (autopilot -> onboard dropped except HEARTBEAT/COMMAND_ACK/STATUSTEXT),
``telemetry-stale@T:D`` (telemetry keeps arriving but every message is a replay of the last one before T),
``obstacle-loss@T:D`` (the perception process is stopped with SIGSTOP for D s), ``pilot-mode@T:MODE`` (a ground
station switches the autopilot to MODE, e.g. POSCTL), ``sigterm@T`` (SIGTERM to the onboard process),
``restart@T`` (SIGKILL the onboard process and start it again while the vehicle flies; the times of faults listed
after it count from the restarted process's return to tracking), ``cpu-hog@T:N[:D]`` (N real busy processes spin
on N cores from T, for D s or to the end of the flight: :class:`sim.cpu_hog.CpuHog`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

FAULT_KINDS = ("link-loss", "setpoint-loss", "telemetry-freeze", "telemetry-stale", "obstacle-loss", "pilot-mode",
               "sigterm", "restart", "cpu-hog")
#: Faults the MAVLink relay injects (the harness starts a relay only when one is asked for).
LINK_FAULTS = ("link-loss", "setpoint-loss", "telemetry-freeze", "telemetry-stale")
#: Faults with a duration ARG.
TIMED_FAULTS = (*LINK_FAULTS, "obstacle-loss")
#: Link fault -> (relay directions, relay mode).
LINK_FAULT_MODES: dict[str, tuple[tuple[str, ...], str]] = {
    "link-loss": (("up", "down"), "drop"),
    "setpoint-loss": (("up",), "drop"),
    "telemetry-freeze": (("down",), "freeze"),
    "telemetry-stale": (("down",), "stale"),
}


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` (in :data:`FAULT_KINDS`) at ``t_s`` after tracking starts, with its ``arg``."""

    kind: str
    t_s: float
    arg: str = ""

    @property
    def duration_s(self) -> float:
        if self.kind == "cpu-hog":
            return self.hog_duration_s or 0.0
        return float(self.arg) if self.arg else 0.0

    @property
    def hog_cores(self) -> int:
        """``cpu-hog``: the number of spinning processes N."""
        return int(self.arg.partition(":")[0])

    @property
    def hog_duration_s(self) -> float | None:
        """``cpu-hog``: D seconds, None = to the end of the flight."""
        d = self.arg.partition(":")[2]
        return float(d) if d else None


def parse_fault(text: str) -> Fault:
    """``KIND@T[:ARG]`` -> Fault (ValueError naming the problem)."""
    kind, at, rest = text.partition("@")
    if not at or kind not in FAULT_KINDS:
        raise ValueError(f"--fault {text!r}: expected KIND@T[:ARG] with KIND in {', '.join(FAULT_KINDS)}")
    t_s, _, arg = rest.partition(":")
    try:
        t = float(t_s)
    except ValueError:
        raise ValueError(f"--fault {text!r}: T {t_s!r} is not a number") from None
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"--fault {text!r}: T must be >= 0")
    if kind in TIMED_FAULTS:
        try:
            d = float(arg)
        except ValueError:
            raise ValueError(f"--fault {text!r}: {kind} needs a duration, e.g. {kind}@5:2") from None
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"--fault {text!r}: duration must be > 0")
    if kind == "cpu-hog":
        _check_hog_arg(text, arg)
    if kind == "pilot-mode":
        from flightstack.link.profiles import FlightMode

        try:
            FlightMode[arg.upper()]
        except KeyError:
            raise ValueError(f"--fault {text!r}: mode {arg!r} unknown (e.g. POSCTL, HOLD, LAND)") from None
    return Fault(kind, t, arg)


def _check_hog_arg(text: str, arg: str) -> None:
    """``N[:D]`` of ``cpu-hog``: N an integer in 1..cpu_count, D > 0 (ValueError naming the problem)."""
    from sim.cpu_hog import validate_hog

    n_text, _, d_text = arg.partition(":")
    try:
        n = int(n_text)
    except ValueError:
        raise ValueError(f"--fault {text!r}: cpu-hog needs a core count N, e.g. cpu-hog@0:1 or cpu-hog@5:1:10 "
                         f"(N=1 for 10 s); got N {n_text!r}") from None
    try:
        d = float(d_text) if d_text else None
    except ValueError:
        raise ValueError(f"--fault {text!r}: cpu-hog duration D {d_text!r} is not a number") from None
    try:
        validate_hog(n, d)
    except ValueError as exc:
        raise ValueError(f"--fault {text!r}: {exc}") from None


class FaultSchedule:
    """When each fault is due. Faults listed after a ``restart`` count from the restarted process's return to
    tracking: :meth:`after_restart` adds them to the pending ones."""

    def __init__(self, faults: list[Fault]) -> None:
        segments: list[list[Fault]] = [[]]
        for f in faults:
            segments[-1].append(f)
            if f.kind == "restart":
                segments.append([])
        self._segments = segments
        self.pending = sorted(self._segments.pop(0), key=lambda f: f.t_s)

    def pop_due(self, t_track_s: float) -> Fault | None:
        """The next fault due at ``t_track_s`` seconds of tracking (removed from the pending ones), else None."""
        if self.pending and self.pending[0].t_s <= t_track_s:
            return self.pending.pop(0)
        return None

    def after_restart(self) -> None:
        """The onboard process restarted: the next segment's faults become pending."""
        nxt = self._segments.pop(0) if self._segments else []
        self.pending = sorted(self.pending + nxt, key=lambda f: f.t_s)

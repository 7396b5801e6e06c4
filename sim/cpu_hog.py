"""A CPU-contention fault: N real processes that spin on N cores (issue 18).

The onboard computer shares its cores (perception on the Jetson; the autopilot and perception processes on a
2-core SITL machine). :class:`CpuHog` reproduces that on purpose::

    with CpuHog(1, duration_s=30.0) as hog:   # one core busy for at most 30 s
        ...fly...
    hog.record()                               # pids, start/stop times, CPU seconds burnt

The spinners are plain ``python -c`` busy loops in ONE process group of their own (the first spinner leads it),
so the whole group is stopped with one ``killpg`` on exit. They are bounded three ways: ``duration_s`` (each
spinner stops itself at its deadline, and a timer stops the group), the parent's death (each spinner checks its
parent and exits when it is gone) and the context manager's exit.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: The spinner: busy loop until the deadline (monotonic clock, inf = none) or the parent's death.
_SPIN_CODE = """
import os, sys, time
parent, deadline, nice = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
if nice:
    try:
        os.nice(nice)
    except OSError:
        pass
x = 0
while True:
    for _ in range(200000):
        x += 1
    if os.getppid() != parent or time.monotonic() >= deadline:
        break
"""

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` from ``/proc`` (0.0 once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return 0.0
    fields = text.rsplit(")", 1)[1].split()  # after "pid (comm)": field 3 (state) is fields[0]
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK  # utime, stime (fields 14 and 15)


def validate_hog(n_cores: Any, duration_s: Any = None, nice: Any = 0) -> None:
    """Raise ValueError naming the field, its value and what is expected."""
    ncpu = os.cpu_count() or 1
    if isinstance(n_cores, bool) or not isinstance(n_cores, int) or not 1 <= n_cores <= ncpu:
        raise ValueError(f"cpu hog n_cores: {n_cores!r}, expected an integer in 1..{ncpu} (this machine's cores)")
    if duration_s is not None and (isinstance(duration_s, bool) or not isinstance(duration_s, (int, float))
                                   or not math.isfinite(duration_s) or duration_s <= 0):
        raise ValueError(f"cpu hog duration_s: {duration_s!r}, expected None or a finite number of seconds > 0")
    if isinstance(nice, bool) or not isinstance(nice, int) or not 0 <= nice <= 19:
        raise ValueError(f"cpu hog nice: {nice!r}, expected an integer in 0..19")


class CpuHog:
    """``n_cores`` busy processes in their own process group, for ``duration_s`` seconds (None: until exit).

    Raises:
        ValueError: ``n_cores`` not in 1..cpu_count, ``duration_s`` not > 0, ``nice`` not in 0..19.
    """

    def __init__(self, n_cores: int, *, duration_s: float | None = None, nice: int = 0) -> None:
        validate_hog(n_cores, duration_s, nice)
        self.n_cores, self.duration_s, self.nice = n_cores, duration_s, nice
        self.procs: list[subprocess.Popen[bytes]] = []
        self.pgid: int | None = None
        self.started_at_s: float | None = None  # time.monotonic()
        self.stopped_at_s: float | None = None
        self.cpu_s = 0.0  # CPU seconds the spinners burnt (sampled at stop)
        self._cpu_seen_s = 0.0  # the most cpu_time_s() has seen (spinners that stopped themselves read 0)
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    @property
    def running(self) -> bool:
        return bool(self.procs) and any(p.poll() is None for p in self.procs)

    def cpu_time_s(self) -> float:
        """CPU seconds the spinners have used so far (the most seen once some stopped themselves)."""
        now = sum(process_cpu_s(p.pid) for p in self.procs if p.poll() is None)
        self._cpu_seen_s = max(self._cpu_seen_s, now)
        return self._cpu_seen_s

    def start(self) -> CpuHog:
        """Start the spinners (once)."""
        with self._lock:
            if self.procs:
                raise RuntimeError("cpu hog: already started")
            deadline = time.monotonic() + self.duration_s if self.duration_s is not None else math.inf
            args = [str(os.getpid()), repr(deadline), str(self.nice)]
            try:
                for _ in range(self.n_cores):
                    p = subprocess.Popen([sys.executable, "-c", _SPIN_CODE, *args], stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         process_group=0 if self.pgid is None else self.pgid)
                    if self.pgid is None:
                        self.pgid = p.pid
                    self.procs.append(p)
            except BaseException:
                self._kill_group()
                raise
            self.started_at_s = time.monotonic()
        if self.duration_s is not None:
            self._timer = threading.Timer(self.duration_s + 0.5, self.stop)
            self._timer.daemon = True
            self._timer.start()
        logger.warning("cpu hog: %d spinner(s) on pids %s (group %s), duration %s s, nice %d", self.n_cores,
                       self.pids, self.pgid, self.duration_s, self.nice)
        return self

    def _kill_group(self) -> None:
        if self.pgid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pgid, signal.SIGKILL)
        for p in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(5.0)

    def stop(self) -> None:
        """Stop the whole group and reap the spinners (idempotent)."""
        with self._lock:
            if not self.procs or self.stopped_at_s is not None:
                return
            self.cpu_s = self.cpu_time_s()
            self._kill_group()
            self.stopped_at_s = time.monotonic()
        if self._timer is not None and self._timer is not threading.current_thread():
            self._timer.cancel()
        logger.warning("cpu hog: stopped pids %s after %.1f s (%.1f CPU s)", self.pids,
                       self.stopped_at_s - (self.started_at_s or self.stopped_at_s), self.cpu_s)

    def record(self) -> dict[str, Any]:
        """What a flight's fault log keeps about the hog."""
        end = self.stopped_at_s if self.stopped_at_s is not None else time.monotonic()
        return {"n_cores": self.n_cores, "duration_s": self.duration_s, "nice": self.nice, "pids": self.pids,
                "pgid": self.pgid, "held_s": None if self.started_at_s is None else end - self.started_at_s,
                "cpu_s": self.cpu_s if self.stopped_at_s is not None else self.cpu_time_s()}

    def __enter__(self) -> CpuHog:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

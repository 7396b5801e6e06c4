"""The SITL run's child processes: each in its own process group, its output teed to a log file and scanned for
patterns; their environment, free loopback ports, and stopping them all."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from flightstack.sitl.hub import BusHub

logger = logging.getLogger(__name__)

#: The onboard process's log line when it starts tracking the mission reference.
TRACK_PATTERN = re.compile(r"-> TRACK")
#: The onboard process's log line when it waits for the pilot (mission.start = "pilot").
PILOT_WAIT_PATTERN = re.compile(r"waiting for the pilot to select OFFBOARD")
PERCEPTION_RATE_HZ = 10.0
#: the simulated autopilot runs this much nicer-than-the-rest (lower nice = more CPU): on a vehicle the autopilot has
#: its own processor, so contention on the companion computer (the onboard process, perception, a cpu-hog fault)
#: must not starve the simulated vehicle (measured: a starved mock fell > 2 s behind real time and froze its plant,
#: 2 of 10 fleet crossings under a hog touched). Needs root / CAP_SYS_NICE; else it runs at the others' priority.
AUTOPILOT_PRIORITY_BOOST = 5
TRUTH_RATE_HZ = 20.0  # the autopilot's truth feed: perception reads the latest pose at 10 Hz; less load than 50


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port that is free on 127.0.0.1 now (UDP by default; ``socket.SOCK_STREAM`` for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def check_zenoh_port(zenoh_port: Any) -> int:
    """``zenoh_port`` if it is a port 0..65535 (0 = a free port), else ValueError."""
    if isinstance(zenoh_port, bool) or not isinstance(zenoh_port, int) or not 0 <= zenoh_port <= 65535:
        raise ValueError(f"--zenoh-port: got {zenoh_port!r}, expected a port 0..65535 (0 = a free port)")
    return zenoh_port


class Child:
    """A child process with its combined output teed to a log file and scanned for patterns."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log_path: Path,
                 watch: re.Pattern[str] | None = None, watch2: re.Pattern[str] | None = None,
                 nice: int = 0) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in wait()
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     bufsize=1, start_new_session=True)
        if nice:
            try:
                os.setpriority(os.PRIO_PROCESS, self.proc.pid, nice)
            except OSError as exc:  # not permitted (needs root / CAP_SYS_NICE for < 0): run at normal priority
                logger.warning("cannot set nice %d for %s: %s", nice, name, exc)
        self.watch = watch
        self.matched_at: float | None = None
        self.watch2 = watch2
        self.matched2_at: float | None = None
        self._reader = threading.Thread(target=self._read, name=f"log-{name}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log.write(line)
            self._log.flush()
            if self.watch is not None and self.matched_at is None and self.watch.search(line):
                self.matched_at = time.monotonic()
            if self.watch2 is not None and self.matched2_at is None and self.watch2.search(line):
                self.matched2_at = time.monotonic()

    def _signal_group(self, sig: int) -> None:
        """Signal the child's whole process group (it leads its own: ``start_new_session``), so that processes it
        started stop with it."""
        with contextlib.suppress(ProcessLookupError, PermissionError):  # the group is gone already
            os.killpg(self.proc.pid, sig)

    def terminate(self) -> None:
        if self.proc.poll() is None:
            self._signal_group(signal.SIGTERM)

    def wait(self, timeout_s: float) -> int:
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            logger.warning("%s did not exit within %.0f s: killing its process group", self.name, timeout_s)
            self._signal_group(signal.SIGKILL)
            rc = self.proc.wait(timeout=5.0)
        self._reader.join(2.0)
        self._log.close()
        return rc

    def tail(self, n: int = 15) -> str:
        try:
            return "".join(self.log_path.read_text(encoding="utf-8", errors="replace").splitlines(True)[-n:])
        except OSError:
            return ""


def child_env(home: Path) -> dict[str, str]:
    """The children's environment: their own HOME / XDG folders under ``home``, unbuffered output, one OpenMP
    thread, no systemd socket, and this repository first on PYTHONPATH."""
    env = dict(os.environ)
    for key, sub in (("HOME", ""), ("XDG_CONFIG_HOME", ".config"), ("XDG_DATA_HOME", ".local/share"),
                     ("XDG_CACHE_HOME", ".cache")):
        p = home / sub if sub else home
        p.mkdir(parents=True, exist_ok=True)
        env[key] = str(p)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("NOTIFY_SOCKET", None)
    repo = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def stop_children(children: list[Child], hub: BusHub | None) -> dict[str, Any] | None:
    """Stop ``children`` in reverse start order (terminate all, then wait up to 20 s each) and close the Zenoh
    ``hub``; returns what the hub saw (None without one)."""
    for c in reversed(children):
        c.terminate()
    for c in reversed(children):
        c.wait(20.0)
    seen = hub.counts() if hub is not None else None
    if hub is not None:
        hub.close()
    return seen

"""The command worker: blocking MAVLink commands (arm, mode, takeoff, land wait for their ACK) off the loop thread."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

logger = logging.getLogger(__name__)


class CommandWorker:
    """Runs blocking MAVLink commands (ACK waits) off the loop thread, one at a time, deduplicated."""

    def __init__(self, execute: Callable[[tuple], str]) -> None:
        self._execute = execute
        self._q: queue.Queue[tuple | None] = queue.Queue()
        self._pending: set[tuple] = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="command-worker", daemon=True)
        self.results: list[tuple[float, tuple, str]] = []
        self.last_result: dict[str, str] = {}  # per command name ("takeoff", "arm", ...): its latest result
        self.n_failed = 0

    def start(self) -> None:
        self._thread.start()

    def submit(self, cmd: tuple) -> bool:
        with self._lock:
            if cmd in self._pending:
                return False
            self._pending.add(cmd)
        self._q.put(cmd)
        return True

    def idle(self) -> bool:
        with self._lock:
            return not self._pending

    def stop(self, timeout_s: float = 3.0) -> None:
        self._q.put(None)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            cmd = self._q.get()
            if cmd is None:
                return
            try:
                result = self._execute(cmd)
            except Exception as exc:  # noqa: BLE001 - a failed command is reported, never fatal
                self.n_failed += 1
                result = f"failed: {type(exc).__name__}: {exc}"
                logger.warning("command %s %s", cmd, result)
            else:
                logger.info("command %s: %s", cmd, result)
            self.results.append((time.monotonic(), cmd, result))
            self.last_result[str(cmd[0])] = result
            with self._lock:
                self._pending.discard(cmd)

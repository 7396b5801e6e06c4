"""The mock autopilot as a child process (``flightstack sim-autopilot``), for tests and the SITL harness."""

from __future__ import annotations

import logging
import subprocess
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


@contextmanager
def autopilot_process(listen_port: int, send_port: int, *, save_dir: str | Path | None = None,
                      extra_args: Sequence[str] = (), env: dict[str, str] | None = None,
                      log_path: str | Path | None = None, stop_timeout_s: float = 10.0) -> Iterator[subprocess.Popen]:
    """``with autopilot_process(p_listen, p_send, save_dir=...) as proc:`` starts the mock autopilot process
    and, on exit, stops it with SIGTERM (so it saves its record), killing it after ``stop_timeout_s``."""
    log = open(log_path, "w") if log_path is not None else None  # noqa: SIM115 - closed below
    proc = spawn(listen_port, send_port, save_dir=save_dir, extra_args=extra_args, env=env, log_file=log)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=stop_timeout_s)
            except subprocess.TimeoutExpired:
                logger.error("mock autopilot pid %d ignored SIGTERM; killing it", proc.pid)
                proc.kill()
                proc.wait(timeout=5.0)
        if log is not None:
            log.close()


def spawn(listen_port: int, send_port: int, *, save_dir: str | Path | None = None,
          extra_args: Sequence[str] = (), env: dict[str, str] | None = None,
          log_file: Any = None) -> subprocess.Popen:
    """Start ``flightstack sim-autopilot`` as a child process (used by tests and the SITL harness)."""
    cmd = [sys.executable, "-m", "flightstack.cli", "sim-autopilot", "--listen-port", str(listen_port),
           "--send-port", str(send_port)]
    if save_dir is not None:
        cmd += ["--save", str(save_dir)]
    cmd += list(extra_args)
    return subprocess.Popen(cmd, env=env, stdout=log_file or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT if log_file else subprocess.DEVNULL)

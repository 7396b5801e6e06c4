"""Benchmark metadata shared by ``flightstack bench`` and the tools/ scripts: git commit, versions, device,
threads, host."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import socket
import subprocess
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=_ROOT, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _version(mod: str) -> str | None:
    try:
        m = __import__(mod)
        return str(getattr(m, "__version__", "unknown"))
    except Exception:  # noqa: BLE001 - an optional package may fail to import in many ways
        return None


def bench_metadata(extra_modules: tuple[str, ...] = ()) -> dict:
    """Metadata dict for a benchmark JSON (JSON-serialisable)."""
    import numpy as np
    import torch

    status = _git("status", "--porcelain")
    cuda = torch.cuda.is_available()
    mods = ("numpy", "scipy", "torch", "piqp", "clarabel", "cvxpy", *extra_modules)
    return {
        "timestamp_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(status) if status is not None else None,
        "hostname": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpu_model": _cpu_model(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "device": torch.cuda.get_device_name(0) if cuda else "cpu",
        "cuda": torch.version.cuda if cuda else None,
        "numpy_config_blas": _blas(np),
        "versions": {m: _version(m) for m in mods},
        "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _blas(np) -> str | None:
    try:
        info = np.show_config(mode="dicts")
        return str(info.get("Build Dependencies", {}).get("blas", {}).get("name"))
    except Exception:  # noqa: BLE001
        return None

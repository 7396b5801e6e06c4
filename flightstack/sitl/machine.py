"""The machine a SITL flight ran on: CPU model and count, load average, CPU busy and steal shares over the flight
(from ``/proc/stat``; empty values where the system has none)."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any


def cpu_times() -> list[int] | None:
    """The aggregate ``cpu`` line of /proc/stat (user nice system idle iowait irq softirq steal ...), or None."""
    try:
        first = Path("/proc/stat").read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    return [int(v) for v in first[1:]] if first and first[0] == "cpu" else None


def usage_between(a: list[int] | None, b: list[int] | None) -> dict[str, Any]:
    """CPU ``busy`` (not idle/iowait) and ``steal`` shares of all CPUs between two :func:`cpu_times` samples."""
    if a is None or b is None or len(a) < 8 or len(b) < 8:
        return {"cpu_busy_share": None, "cpu_steal_share": None}
    d = [y - x for x, y in zip(a, b, strict=False)]
    total = sum(d[:8]) or 1
    return {"cpu_busy_share": round(1.0 - (d[3] + d[4]) / total, 3), "cpu_steal_share": round(d[7] / total, 3)}


def machine_info() -> dict[str, Any]:
    """CPU model, CPU count and the load average now."""
    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {"cpu_model": model, "cpu_count": os.cpu_count(), "load_avg_at_start": load, "host": platform.node()}

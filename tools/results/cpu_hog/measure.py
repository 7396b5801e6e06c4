"""Issue 18 measurements: SITL flights with a CPU hog on 1 of the machine's cores, one flight at a time.

    .venv/bin/python tools/results/cpu_hog/measure.py wall 10     # `make demo`'s flight + --fault cpu-hog@0:1
    .venv/bin/python tools/results/cpu_hog/measure.py fleet 10    # sitl --fleet crossing inside CpuHog(1)

Per run, one JSON line in tools/results/cpu_hog/<kind>_runs.jsonl: success, the verdict, deadline misses, solve
times, the fleet's exact separation (parts grown by 0.2 m), the hog's pids/CPU seconds, the machine load (load
average before/after and the busy fraction of all cores over the run, from /proc/stat).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO))
from sim.cpu_hog import CpuHog  # noqa: E402

OUT = Path(__file__).resolve().parent


def _cpu_times() -> tuple[int, int, int]:
    """(total, idle + iowait, steal) jiffies of all cores (/proc/stat; steal: taken by the host, 8th field)."""
    vals = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = vals[3] + vals[4]
    steal = vals[7] if len(vals) > 7 else 0
    return sum(vals), idle, steal


def _vehicle(r: dict) -> dict:
    st = {k: v for k, v in (r.get("solve_time_s") or {}).items() if isinstance(v, (int, float)) and v == v}  # no NaN
    return {k: r.get(k) for k in ("success", "reached_goal", "landed", "collision", "onboard_outcome",
                                  "deadline_misses", "loop_iterations", "deadline_miss_fraction",
                                  "max_setpoint_gap_s")} | {
        "solve_median_ms": None if st.get("median") is None else 1e3 * st["median"],
        "solve_p95_ms": None if st.get("p95") is None else 1e3 * st["p95"],
        "solve_max_ms": None if st.get("max") is None else 1e3 * st["max"]}


def diagnose(run_dir: Path) -> dict:
    """Why a flight went as it did, from its logs: planner stalls, onboard transitions, autopilot failsafes."""
    out: dict = {}
    for log in sorted(run_dir.rglob("onboard*.log")):
        text = log.read_text(errors="replace")
        key = str(log.relative_to(run_dir))
        out[key] = {
            "no_escape_candidate_lines": text.count("no escape candidate accepted"),
            "transitions": [ln.split("flightstack.onboard.loop: ", 1)[1][:160] for ln in text.splitlines()
                            if "flightstack.onboard.loop: " in ln and " -> " in ln]}
    for log in sorted(run_dir.rglob("autopilot.log")):
        # the mock autopilot fell > 2 s behind real time (starved) and skipped its plant ahead: its sim clock jumps
        out[str(log.relative_to(run_dir))] = {"plant_skips_behind_real_time": log.read_text(
            errors="replace").count("behind real time; skipping the plant ahead")}
    for ap in sorted(run_dir.rglob("autopilot.json")):
        ev = json.loads(ap.read_text()).get("events", [])
        out[str(ap.relative_to(run_dir))] = [
            {k: e.get(k) for k in ("t_s", "event", "new", "source", "reason")} for e in ev
            if e["event"] in ("failsafe", "failsafe_action") or (e["event"] == "mode" and e.get("source") != "command")]
    return out


def _commit() -> str:
    """The code the run flew: the short commit, ``-dirty`` with uncommitted changes outside tools/results/ (where
    these runs append their own records)."""
    git = ["git", "-C", str(REPO)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no", "--", ".", ":!tools/results"],
                           capture_output=True, text=True)
    return head + ("-dirty" if dirty.stdout.strip() else "")


def one(kind: str, i: int, tmp: Path) -> dict:
    res = tmp / f"{kind}{i}.json"
    cmd = [str(REPO / ".venv/bin/flightstack"), "sitl", "--headless", "--zenoh-port", "0", "--result-json", str(res)]
    if kind == "wall":
        cmd += ["--scenario", "wall", "--save", str(tmp / f"wall{i}"), "--fault", "cpu-hog@0:1"]
    else:
        cmd += ["--fleet", "crossing", "--save", str(tmp / f"fleet{i}")]
    cmd += os.environ.get("MEASURE_SITL_ARGS", "").split()  # e.g. planner options of an A/B run (recorded in cmd)
    load0, (tot0, idle0, steal0), t0 = os.getloadavg(), _cpu_times(), time.monotonic()
    hog = CpuHog(1) if kind == "fleet" else None
    if hog:
        hog.start()
    try:
        with open(tmp / f"{kind}{i}.log", "w") as log:
            p = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, timeout=400, check=False)
    finally:
        if hog:
            hog.stop()
    (tot1, idle1, steal1), wall = _cpu_times(), time.monotonic() - t0
    rec: dict = {"run": i, "kind": kind, "cmd": " ".join(cmd[1:]), "rc": p.returncode, "wall_s": round(wall, 1),
                 "loadavg_before": load0, "loadavg_after": os.getloadavg(),
                 "machine_busy_fraction": round(1 - (idle1 - idle0) / max(tot1 - tot0, 1), 3),
                 # the host's share of our cores (a run above a few per cent is not a 1-of-2-cores hog run)
                 "host_steal_fraction": round((steal1 - steal0) / max(tot1 - tot0, 1), 3),
                 "ncpu": os.cpu_count(), "commit": _commit()}
    try:
        r = json.loads(res.read_text())
    except (OSError, ValueError) as exc:
        rec["error"] = f"no result JSON: {exc}; log tail: {(tmp / f'{kind}{i}.log').read_text()[-1500:]}"
        return rec
    rec["success"] = r.get("success")
    rec["problems"] = r.get("problems")
    if kind == "wall":
        rec |= _vehicle(r)
        rec["hog"] = [f for f in r.get("faults", []) if f.get("arg") == "cpu-hog" or f.get("kind") == "cpu-hog"]
        rec["collision_event"] = r.get("collision_event")
        rec["phases_tail"] = (r.get("phases") or [])[-4:]
    else:
        rec["hog"] = hog.record() if hog else None
        rec["vehicles"] = {v: _vehicle(x) for v, x in r.get("vehicles", {}).items()}
        rec["separation"] = {k: v for k, v in (r.get("separation") or {}).items() if k != "time_axis"}
        rec["phases_tail"] = (r.get("phases") or [])[-6:]
    rec["diagnosis"] = diagnose(tmp / f"{kind}{i}")
    if kind == "wall" and r.get("collision_event"):
        rec["collision_event"] = r["collision_event"]
    if not rec["success"]:
        rec["log_tail"] = (tmp / f"{kind}{i}.log").read_text()[-3000:]
    return rec


def backfill(tmp: Path) -> None:
    """Add ``diagnosis`` to the records of runs flown before it existed (their folders still in ``tmp``)."""
    for kind in ("wall", "fleet"):
        p = OUT / f"{kind}_runs.jsonl"
        if not p.exists():
            continue
        recs = [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
        for r in recs:
            if (tmp / f"{kind}{r['run']}").is_dir():
                r["diagnosis"] = diagnose(tmp / f"{kind}{r['run']}")
        p.write_text("".join(json.dumps(r) + "\n" for r in recs))


def main() -> None:
    if sys.argv[1] == "backfill":
        backfill(Path(sys.argv[2]))
        return
    kind, n = sys.argv[1], int(sys.argv[2])
    first = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    tmp = Path(tempfile.mkdtemp(prefix=f"cpuhog-{kind}-"))
    for i in range(first, first + n):
        rec = one(kind, i, tmp)
        with open(OUT / f"{kind}_runs.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(json.dumps({k: rec.get(k) for k in ("run", "success", "rc", "wall_s", "machine_busy_fraction",
                                                 "host_steal_fraction")}),
              flush=True)


if __name__ == "__main__":
    main()

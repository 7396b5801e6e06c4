"""Summarise tools/results/cpu_hog/{wall,fleet}_runs.jsonl into tools/results/cpu_hog/summary.md."""

from __future__ import annotations

import json
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _busy(r: dict) -> str:
    """The busy fraction of all cores, with the host's steal where the run recorded it (from run 100 on)."""
    st = r.get("host_steal_fraction")
    return f"{r.get('machine_busy_fraction')}" + ("" if st is None else f" (steal {st})")


def _load(name: str) -> list[dict]:
    p = HERE / f"{name}_runs.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []


def _f(x: object, fmt: str = ".1f") -> str:
    return "-" if x is None else format(x, fmt)


def _why(r: dict) -> str:
    """The failure's causes from the run's diagnosis (logs): planner stall, failsafes, autopilot failsafes, contact."""
    if r.get("success"):
        return ""
    if r.get("error"):
        return r["error"][:200]
    bits: list[str] = []
    for key, d in (r.get("diagnosis") or {}).items():
        who = next((c for c in key.split("/") if c.startswith("uav")), "")
        if isinstance(d, dict) and "plant_skips_behind_real_time" in d:
            if d["plant_skips_behind_real_time"]:
                bits.append(f"{who} mock autopilot starved: {d['plant_skips_behind_real_time']} plant skips of > 2 s")
        elif isinstance(d, dict):
            if d["no_escape_candidate_lines"]:
                bits.append(f"{who} stall: {d['no_escape_candidate_lines']} ticks 'no escape candidate accepted'")
            fs = [t.split(":")[0] for t in d["transitions"] if "FAILSAFE" in t.split(":")[0]]
            if fs:
                bits.append(f"{who} " + ", ".join(dict.fromkeys(fs)))
        elif d and any(e["event"] == "failsafe" for e in d):
            bits.append(f"{who} autopilot " + ", ".join(f"{e['event']} {e.get('reason') or e.get('new')} at "
                                                       f"{e['t_s']} s" for e in d if e["event"] == "failsafe"))
    ce = r.get("collision_event")
    if ce:
        bits.append(f"contact {ce.get('part_name')} vs {ce.get('obstacle_name')} alpha* {ce.get('alpha'):.3f} at "
                    f"{ce.get('t_s')} s, z {ce['pos_enu_m'][2]:.2f} m")
    for v, x in (r.get("vehicles") or {}).items():
        if not x.get("success"):
            bits.append(f"{v}: {x.get('onboard_outcome')}")
    outcome = r.get("onboard_outcome")
    if outcome:
        bits.append(str(outcome))
    return "; ".join(b.strip() for b in bits if b.strip())[:400] or " / ".join(r.get("phases_tail") or [])[:200]


def _skips(r: dict) -> int:
    """Mock-autopilot plant skips (> 2 s behind real time) over the run's autopilots."""
    return sum(d.get("plant_skips_behind_real_time", 0) for d in (r.get("diagnosis") or {}).values()
               if isinstance(d, dict))


def _options(cmd: str) -> str:
    """The planner options an A/B run passed (``--planner-option K=V`` in its command), or ""."""
    words = cmd.split()
    opts = [words[i + 1] for i, w in enumerate(words[:-1]) if w == "--planner-option"]
    return f" with {', '.join(opts)}" if opts else ""


def _by_code(runs: list[dict]) -> list[tuple[str, list[dict]]]:
    """The runs grouped by the code they flew (``commit``; the first runs recorded none) and the planner options
    they passed, in order of first run."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        c = r.get("commit")
        key = (f"code {c}" if c else "code before 5386322 (2026-12-21 09:06-09:35 UTC)") + _options(r.get("cmd", ""))
        groups.setdefault(key, []).append(r)
    return list(groups.items())


def main() -> None:
    lines = ["# Flights with a CPU hog on 1 of the 2 cores (issue 18)", "",
             "Made by `measure.py` (one flight at a time; other sessions shared the machine: see the busy fraction; "
             "from run 100 on, the host's CPU steal too).",
             ""]
    for code, wall in _by_code(_load("wall")):
        ok = sum(bool(r.get("success")) for r in wall)
        lines += [f"## Wall SITL flight (`make demo`'s command + `--fault cpu-hog@0:1`), {code}: {ok}/{len(wall)} "
                  "succeeded",
                  "", "| run | success | reached | landed | collision | misses/ticks | solve median/p95/max ms | "
                  "max setpoint gap s | hog CPU s | machine busy | load 1 min | mock autopilot skips | why not |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in wall:
            hog = [h for h in r.get("hog") or [] if h.get("kind") == "restore"]
            lines.append(
                f"| {r['run']} | {r.get('success')} | {r.get('reached_goal')} | {r.get('landed')} | "
                f"{r.get('collision')} | {r.get('deadline_misses')}/{r.get('loop_iterations')} | "
                f"{_f(r.get('solve_median_ms'))}/{_f(r.get('solve_p95_ms'))}/{_f(r.get('solve_max_ms'))} | "
                f"{_f(r.get('max_setpoint_gap_s'), '.2f')} | {_f(hog[0].get('cpu_s') if hog else None)} | "
                f"{_busy(r)} | {r['loadavg_before'][0]:.2f} | {_skips(r)} | {_why(r)} |")
        lines.append("")
    for code, fleet in _by_code(_load("fleet")):
        ok = sum(bool(r.get("success")) for r in fleet)
        flew = [r for r in fleet if all(v.get("reached_goal") for v in (r.get("vehicles") or {}).values())
                and r.get("vehicles")]
        kept = sum(bool((r.get("separation") or {}).get("ok")) for r in flew)
        lines += [f"## Fleet crossing (`sitl --fleet crossing` inside `CpuHog(1)`), {code}: {ok}/{len(fleet)} "
                  "succeeded, "
                  f"{len(flew)}/{len(fleet)} with both vehicles at their goals, of which {kept} kept the bodies "
                  ">= 0.2 m apart by the exact test (runs where a vehicle never crossed say nothing about it)", "",
                  "| run | success | min centre distance m | min alpha* (parts grown 0.2 m) | bodies touched | "
                  "uav1 misses/ticks, solve median ms | uav2 misses/ticks, solve median ms | hog CPU s | "
                  "machine busy | load 1 min | mock autopilot skips | why not |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in fleet:
            sep = r.get("separation") or {}
            vs = r.get("vehicles") or {}
            cells = [f"{v.get('deadline_misses')}/{v.get('loop_iterations')}, {_f(v.get('solve_median_ms'))}"
                     for v in (vs.get("uav1", {}), vs.get("uav2", {}))]
            lines.append(
                f"| {r['run']} | {r.get('success')} | {_f(sep.get('min_center_distance_m'), '.2f')} | "
                f"{_f(sep.get('min_alpha_grown'), '.3f')} | {sep.get('bodies_touched')} | {cells[0]} | {cells[1]} | "
                f"{_f((r.get('hog') or {}).get('cpu_s'))} | {_busy(r)} | "
                f"{r['loadavg_before'][0]:.2f} | {_skips(r)} | {_why(r)} |")
        lines.append("")
    (HERE / "summary.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()

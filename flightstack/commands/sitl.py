"""`flightstack sitl`: a full simulated flight with every part in its own process, talking over loopback
(the harness: :mod:`flightstack.sitl`).

The mock PX4 autopilot (``flightstack sim-autopilot``), the simulated perception (``flightstack perception``) and
the onboard process (``flightstack run --config``, with the deployed configuration
``deploy/jetson/flightstack.toml`` and only what a SITL run must change overridden) on 127.0.0.1; the flight is
judged from the autopilot's ground truth (collision by the exact scale test, goal reached, navigation time, cost,
deadline misses, setpoint gaps). The phases are printed as they happen (processes up, armed, takeoff, tracking
with the distance to the goal, landing, verdict).

Exit code 0 only on success (goal reached, landed, no collision), 1 on a failed flight, 2 on bad arguments.
``--save DIR`` writes ``flight.json``, ``trajectory.npz`` (the autopilot's ground truth) and ``world.json``
like ``flightstack fly --save``, plus the processes' logs, the onboard and perception summaries and the .rrd
recording. Faults: ``--fault KIND@T[:ARG]`` (:mod:`flightstack.sitl.faults`); a batch: ``--seeds``
(:mod:`flightstack.sitl.batch`); two vehicles: ``--fleet`` (:mod:`flightstack.sitl.fleet`).

``--autopilot px4-sitl``: real PX4 SITL (SIH) instead of the mock (:mod:`flightstack.sitl.px4`; the px4-sitl kit's
build from ``PX4_SITL_DIR`` or ``--px4-sitl-dir``, else exit 2 naming both), judged on SIH's truth; obstacles in
the estimate's frame (default) or, with ``--perception-frame truth``, a prior map in the true frame. It also saves
``estimate.npz``, ``px4_record.json`` and ``px4/`` (truth.npz, PX4's console log and .ulg) in the run folder.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from flightstack.commands.sitl_batch import run_seeds
from flightstack.commands.sitl_common import EXIT_USAGE, finish, print_result, say, work_dir
from flightstack.commands.sitl_fleet import run_fleet
from flightstack.sitl.faults import FAULT_KINDS, Fault, parse_fault
from flightstack.sitl.harness import DEFAULT_VEHICLE, DEFAULT_ZENOH_PORT, run_sitl
from flightstack.sitl.processes import child_env, free_port  # re-exported: tests/test_onboard_process.py
from flightstack.sitl.result import SitlResult, save_flight_dir, summary_text

__all__ = ["add_arguments", "child_env", "free_port", "parse_fault", "run", "run_sitl"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="wall", help="world to fly (sim.world: paper, wall, gap, corridor)")
    parser.add_argument("--seed", type=int, default=None, help="scenario seed (default 0)")
    parser.add_argument("--seeds", default=None, metavar="A-B[,C,...]",
                        help="a batch: one flight per seed (e.g. 0-49 or 1,4,9-12), one after another, into --save "
                        "DIR (flightstack.sitl.batch: batch.jsonl, batch_summary.json, batch.md)")
    parser.add_argument("--resume", action="store_true", help="with --seeds: continue the batch in --save DIR "
                        "(fly only the seeds it has no record of)")
    parser.add_argument("--planner", default="scale_admm", help="planner name (flightstack.planners.registry)")
    parser.add_argument("--planner-option", action="append", default=[], metavar="KEY=VALUE",
                        help="planner option (VALUE parsed as JSON, else a string); repeatable. They update the "
                        "deployed config's planner options (deploy/jetson/flightstack.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="overrides",
                        help="onboard config override, e.g. failsafe.on_sigterm=handback (VALUE as JSON/string)")
    parser.add_argument("--headless", action="store_true", help="do not open a Rerun viewer on the recording")
    parser.add_argument("--save", default=None, metavar="DIR", help="write flight.json, trajectory.npz, world.json "
                        "(+ logs, onboard summary, flight.rrd) into DIR")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARG]",
                        help=f"inject a fault T s after tracking starts; KIND in {', '.join(FAULT_KINDS)}")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="wall-clock limit for the whole flight (default: scenario limit + 60 s)")
    parser.add_argument("--autopilot", choices=("px4", "ardupilot", "px4-sitl"), default="px4",
                        help="mock autopilot personality (sim-autopilot --personality) and the onboard link profile "
                        "(link.autopilot); px4-sitl: real PX4 SITL (SIH) from PX4_SITL_DIR or --px4-sitl-dir "
                        "(flightstack.sitl.px4)")
    parser.add_argument("--px4-sitl-dir", default=None, metavar="DIR",
                        help="with --autopilot px4-sitl: the px4-sitl kit's WORKDIR (default $PX4_SITL_DIR)")
    parser.add_argument("--perception-frame", choices=("estimate", "truth"), default="estimate",
                        help="with --autopilot px4-sitl: obstacles in the autopilot's estimate frame (measured "
                        "relative to the true pose, as a camera mapped with the estimate; default) or a prior map "
                        "in the true world frame (the estimate's error counts in full)")
    parser.add_argument("--autopilot-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for `flightstack sim-autopilot`, one token per use "
                        "(e.g. --autopilot-arg=--gust-std=0.5)")
    parser.add_argument("--perception-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for `flightstack perception`, one token per use "
                        "(e.g. --perception-arg=--dropout=0.2)")
    parser.add_argument("--vehicle", default=DEFAULT_VEHICLE,
                        help=f"vehicle name, keys flightstack/<vehicle>/... (default {DEFAULT_VEHICLE})")
    parser.add_argument("--zenoh-port", type=int, default=DEFAULT_ZENOH_PORT, metavar="PORT",
                        help="port of the Zenoh session others join, tcp/127.0.0.1:PORT (default "
                        f"{DEFAULT_ZENOH_PORT}; 0 = a free port)")
    parser.add_argument("--pilot-start", action="store_true", help="fly with mission.start = 'pilot' (the deployed "
                        "default): a ground station selects OFFBOARD and arms, as the pilot would")
    parser.add_argument("--nice", type=int, default=0, metavar="N",
                        help="run the SITL processes at this nice value (e.g. -5 on a busy machine; < 0 needs root): "
                        "on the vehicle the autopilot and the onboard computer do not share CPUs with other work")
    parser.add_argument("--fleet", default=None, metavar="NAME",
                        help="two-vehicle flight instead (flightstack.sitl.fleet): 'crossing' = uav1 and uav2 "
                        "on routes that cross at the same time, each avoiding the other's published plan "
                        "(--set fleet.avoid_vehicles=false to fly blind to each other)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--result-json", default=None, metavar="FILE", help="write the full result as JSON")


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _kv(items: list[str], what: str) -> dict[str, Any]:
    out = {}
    for item in items:
        key, eq, val = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{what} {item!r}: expected KEY=VALUE")
        value = _parse_value(val)
        if _has_null(value):
            raise ValueError(f"{what} {item!r}: null is not allowed (the onboard config is TOML, which has no null); "
                             "give a value, e.g. reference_lead_s=1e9 for the time-indexed reference")
        out[key.strip()] = value
    return out


def _has_null(value: Any) -> bool:
    if value is None:
        return True
    if isinstance(value, list):
        return any(_has_null(v) for v in value)
    if isinstance(value, dict):
        return any(_has_null(v) for v in value.values())
    return False


def _open_viewer(rrd: Path) -> None:
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"  recording: {rrd} (no display; view it with `rerun {rrd}`)")
        return
    exe = shutil.which("rerun")
    if exe is None:
        print(f"  recording: {rrd} (`rerun` viewer not found on PATH)")
        return
    subprocess.Popen([exe, str(rrd)], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(f"  recording: {rrd} (opened in the Rerun viewer)")


def run(args: argparse.Namespace) -> int:
    try:
        faults = [parse_fault(f) for f in args.fault]
        planner_options = _kv(args.planner_option, "--planner-option")
        overrides = _kv(args.overrides, "--set")
        from sim.world import list_scenarios

        if args.scenario not in list_scenarios():
            raise ValueError(f"--scenario {args.scenario!r}: expected one of {', '.join(list_scenarios())}")
        if args.seed is not None and args.seed < 0:
            raise ValueError(f"--seed: expected an integer >= 0, got {args.seed}")
        seeds = None
        if args.seeds is not None:
            from flightstack.sitl.batch import parse_seeds

            seeds = parse_seeds(args.seeds)
            for bad, why in ((args.seed is not None, "--seed"), (not args.save, "no --save DIR"),
                             (args.fleet is not None, "--fleet")):
                if bad:
                    raise ValueError(f"--seeds: a batch needs --save DIR (its folder) and takes no --seed or "
                                     f"--fleet; got {why}")
        elif args.resume:
            raise ValueError("--resume: only with --seeds (a batch)")
        if args.autopilot == "px4-sitl":
            for bad, why in ((faults, "--fault"), (args.pilot_start, "--pilot-start"), (args.fleet, "--fleet"),
                             (args.autopilot_arg, "--autopilot-arg"), (args.perception_arg, "--perception-arg")):
                if bad:
                    raise ValueError(f"--autopilot px4-sitl: {why} is not supported with real PX4 (mock only)")
            from sim.px4_sih import Px4SitlMissing, px4_sitl_dir

            try:
                px4_sitl_dir(args.px4_sitl_dir)
            except Px4SitlMissing as exc:
                raise ValueError(f"--autopilot px4-sitl: {exc}") from None
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    seed = 0 if args.seed is None else args.seed

    def _interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)  # children are stopped by run_sitl's cleanup
    if args.fleet is not None:
        return run_fleet(args, planner_options, overrides, seed)
    if seeds is not None:
        return run_seeds(args, seeds, planner_options, overrides, faults,
                         fly=lambda s, work: _fly_one(args, s, work, planner_options, overrides, faults))
    work, tmp = work_dir(args, "sitl")
    try:
        result = _fly_one(args, seed, work, planner_options, overrides, faults)
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    if args.save and result.trajectory is not None and len(result.trajectory["t"]):
        save_flight_dir(Path(args.save), args.planner, result,
                        {"wall_s": result.wall_s, "faults": [f.__dict__ for f in faults]})
    saved = f"  saved: {args.save} (flight.json, trajectory.npz, world.json; logs in {work})" if args.save else ""
    print_result(args, result.to_dict(), summary_text(result.scenario_obj, args.planner, result), saved)
    if not args.headless and (work / "flight.rrd").exists():
        _open_viewer(work / "flight.rrd")
    return finish(tmp, result.success)


def _fly_one(args: argparse.Namespace, seed: int, work: Path, planner_options: dict[str, Any],
             overrides: dict[str, Any], faults: list[Fault]) -> SitlResult:
    """One SITL flight of ``seed`` with the command line's options (:func:`run_sitl`, or
    :func:`flightstack.sitl.px4.run_px4_sitl` for real PX4)."""
    if args.autopilot == "px4-sitl":
        from flightstack.sitl.px4 import run_px4_sitl

        return run_px4_sitl(args.scenario, seed, planner=args.planner, planner_options=planner_options,
                            overrides=overrides, work=work, timeout_s=args.timeout, sitl_dir=args.px4_sitl_dir,
                            perception_frame=args.perception_frame, nice=args.nice, vehicle=args.vehicle,
                            zenoh_port=args.zenoh_port, progress=None if args.json else say)
    return run_sitl(args.scenario, seed, planner=args.planner, planner_options=planner_options,
                    overrides=overrides, faults=faults, work=work, timeout_s=args.timeout,
                    autopilot_args=list(args.autopilot_arg), pilot_start=args.pilot_start, nice=args.nice,
                    perception_args=list(args.perception_arg), vehicle=args.vehicle,
                    zenoh_port=args.zenoh_port, autopilot=args.autopilot, progress=None if args.json else say)

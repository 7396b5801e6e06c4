"""`flightstack sitl --seeds A-B --save DIR`: a SITL batch (:func:`flightstack.sitl.batch.run_batch`), printed."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flightstack.commands.sitl_common import EXIT_FAILURE, EXIT_SUCCESS, EXIT_USAGE, json_default
from flightstack.sitl.faults import Fault
from flightstack.sitl.result import SitlResult, save_flight_dir


def run_seeds(args: argparse.Namespace, seeds: list[int], planner_options: dict[str, Any],
              overrides: dict[str, Any], faults: list[Fault], fly: Callable[[int, Path], SitlResult]) -> int:
    """``--seeds``: ``fly(seed, work_dir)`` for each seed into ``--save DIR``; the exit code."""
    from flightstack.sitl.batch import run_batch

    options = {"scenario": args.scenario, "planner": args.planner, "planner_options": planner_options,
               "overrides": overrides, "faults": [f.__dict__ for f in faults], "autopilot": args.autopilot,
               "autopilot_args": list(args.autopilot_arg), "perception_args": list(args.perception_arg),
               "pilot_start": bool(args.pilot_start), "seeds": seeds}
    if args.autopilot == "px4-sitl":
        options["perception_frame"] = args.perception_frame

    def save(flight_dir: Path, result: SitlResult) -> None:
        if result.trajectory is not None and len(result.trajectory["t"]):
            save_flight_dir(flight_dir, args.planner, result,
                            {"wall_s": result.wall_s, "faults": [f.__dict__ for f in faults]})

    try:
        summary, interrupted = run_batch(Path(args.save), seeds, resume=args.resume, fly=fly, save=save,
                                         options=options, progress=print)
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    if args.result_json:
        Path(args.result_json).write_text(json.dumps(summary, indent=1, default=json_default))
    if args.json:
        print(json.dumps(summary, default=json_default))
    else:
        print((Path(args.save) / "batch.md").read_text())
    return EXIT_SUCCESS if (not interrupted and summary["flights"] == len(seeds)
                            and summary["successes"] == len(seeds)) else EXIT_FAILURE

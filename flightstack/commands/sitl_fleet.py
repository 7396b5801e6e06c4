"""`flightstack sitl --fleet NAME`: the two-vehicle SITL flight (:func:`flightstack.sitl.fleet.run_sitl_fleet`),
printed."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from flightstack.commands.sitl_common import EXIT_USAGE, finish, print_result, say, work_dir


def run_fleet(args: argparse.Namespace, planner_options: dict[str, Any], overrides: dict[str, Any], seed: int) -> int:
    """``--fleet NAME`` with the command line's options; the exit code."""
    from flightstack.sitl.fleet import fleet_summary_text, run_sitl_fleet

    avoid = bool(overrides.pop("fleet.avoid_vehicles", True))
    work, tmp = work_dir(args, "sitl-fleet")
    try:
        result = run_sitl_fleet(args.fleet, work=work, planner=args.planner, planner_options=planner_options,
                                avoid_vehicles=avoid, overrides=overrides, timeout_s=args.timeout, nice=args.nice,
                                zenoh_port=args.zenoh_port, seed=seed, progress=None if args.json else say)
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    print_result(args, result, fleet_summary_text(result), "")
    return finish(tmp, result["success"])

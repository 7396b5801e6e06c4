"""`flightstack fly`: one in-process closed-loop flight (lockstep simulation) and its outcome.

Example: ``flightstack fly --scenario paper --seed 3 --planner scale_admm --compute-scale 1 --save out/``.
Exit code 0 when the flight succeeds (goal reached without collision), 1 when it fails (collision or timeout, or
``--save`` could not write), 2 on invalid arguments (the message names the argument and lists the valid values).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

EXIT_SUCCESS, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sim.world import list_scenarios

    parser.add_argument("--scenario", default="paper", help=f"world to fly: {', '.join(list_scenarios())} "
                        "(default: paper)")
    parser.add_argument("--seed", default=0, type=_int_arg, help="scenario seed (integer >= 0, default 0)")
    parser.add_argument("--planner", default="scale_admm", help="planner name (default: scale_admm); an unknown "
                        "name lists the valid ones")
    parser.add_argument("--planner-option", action="append", default=[], metavar="KEY=VALUE",
                        help="planner configuration option (VALUE parsed as JSON, else a string); repeatable")
    parser.add_argument("--compute-scale", default=1.0, type=float, metavar="K",
                        help="multiply measured compute times by K to emulate a slower computer (>= 0, default 1)")
    parser.add_argument("--max-time", default=None, type=float, metavar="S",
                        help="simulated-time limit in seconds (default: the scenario's)")
    parser.add_argument("--planner-period", default=0.1, type=float, metavar="S",
                        help="planner tick period in seconds (default 0.1)")
    parser.add_argument("--save", default=None, metavar="DIR",
                        help="write flight.json, trajectory.npz and world.json into DIR")
    parser.add_argument("--rrd", default=None, metavar="FILE",
                        help="record the flight to a Rerun .rrd file (vehicle, plans, obstacles, metrics, events)")
    parser.add_argument("--no-stop-on-collision", action="store_true",
                        help="keep flying after a collision (it is still recorded and the flight fails)")
    parser.add_argument("--cpu-hog", default=0, type=_int_arg, metavar="N",
                        help="N real busy processes spin on N cores for the whole flight (CPU contention; default "
                        "0); their pids and CPU seconds go to the JSON output and DIR/cpu_hog.json")
    parser.add_argument("--json", action="store_true", help="print the outcome and metrics as JSON")


def _int_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _error(msg: str) -> int:
    sys.stderr.write(f"flightstack fly: error: {msg}\n")
    return EXIT_USAGE


def planner_names() -> list[str]:
    """Planner names the registry accepts (empty if the registry is not available)."""
    try:
        from flightstack.planners import registry
    except ImportError:
        return []
    return sorted(str(n) for n in registry.planner_names())


def _parse_options(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--planner-option: expected KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def _validate(args: argparse.Namespace) -> str | None:
    from sim.world import list_scenarios

    if args.scenario not in list_scenarios():
        return f"--scenario: unknown scenario {args.scenario!r}; valid: {', '.join(list_scenarios())}"
    if args.seed < 0:
        return f"--seed: expected an integer >= 0, got {args.seed}"
    if not (math.isfinite(args.compute_scale) and args.compute_scale >= 0):
        return f"--compute-scale: expected a finite number >= 0, got {args.compute_scale}"
    if args.max_time is not None and not (math.isfinite(args.max_time) and args.max_time > 0):
        return f"--max-time: expected a positive number of seconds, got {args.max_time}"
    if not (math.isfinite(args.planner_period) and args.planner_period > 0):
        return f"--planner-period: expected a positive number of seconds, got {args.planner_period}"
    hog_n = getattr(args, "cpu_hog", 0)
    if hog_n:
        from sim.cpu_hog import validate_hog

        try:
            validate_hog(hog_n)
        except ValueError as exc:
            return f"--cpu-hog: {exc} (0 = none)"
    return None


def _make_planner(name: str, options: dict[str, Any]) -> Any:
    from flightstack.planners import registry

    return registry.make_planner(name, **options)


def run(args: argparse.Namespace) -> int:
    problem = _validate(args)
    if problem:
        return _error(problem)
    try:
        options = _parse_options(list(getattr(args, "planner_option", []) or []))
    except ValueError as exc:
        return _error(str(exc))
    try:
        from flightstack.planners import registry

        registry.resolve_name(args.planner)
    except ImportError as exc:
        return _error(f"--planner: the planner registry cannot be imported ({exc})")
    except ValueError:
        return _error(f"--planner: unknown planner {args.planner!r}; valid: {', '.join(planner_names())}")
    try:
        planner = _make_planner(args.planner, options)
    except ImportError as exc:
        return _error(f"--planner: planner {args.planner!r} cannot be imported ({exc})")
    except (ValueError, KeyError, TypeError) as exc:
        return _error(f"--planner-option for {args.planner!r}: {exc}")

    from sim.lockstep import LockstepError, fly
    from sim.world import make_scenario

    scenario = make_scenario(args.scenario, args.seed)
    recorder = None
    if getattr(args, "rrd", None):
        from flightstack.record import FlightRecorder

        recorder = FlightRecorder(args.rrd)
    from sim.cpu_hog import CpuHog

    hog = CpuHog(args.cpu_hog) if getattr(args, "cpu_hog", 0) else None
    try:
        if hog is not None:
            hog.start()
        result = fly(scenario, planner, compute_scale=args.compute_scale, planner_period_s=args.planner_period,
                     max_time_s=args.max_time, stop_on_collision=not args.no_stop_on_collision, record=recorder)
    except LockstepError as exc:
        return _error(str(exc))
    finally:
        if hog is not None:
            hog.stop()
        if recorder is not None:
            recorder.close()
    hog_record = hog.record() if hog is not None else None
    saved = None
    save_error = None
    if args.save:
        try:
            saved = str(result.save(args.save))
            if hog_record is not None:
                (Path(saved) / "cpu_hog.json").write_text(json.dumps(hog_record, indent=1))
        except OSError as exc:
            save_error = f"--save: cannot write the flight to {args.save!r} ({exc})"
    if args.json:
        d = result.to_dict()
        out = {k: d[k] for k in ("scenario", "seed", "planner", "outcome", "metrics", "collision_event", "config")}
        out["saved_to"] = saved
        out["cpu_hog"] = hog_record
        sys.stdout.write(json.dumps(out, indent=1) + "\n")
    else:
        sys.stdout.write(result.summary_text() + "\n")
        if saved:
            sys.stdout.write(f"  saved to {saved}\n")
        if hog_record is not None:
            sys.stdout.write(f"  cpu hog: {hog_record['n_cores']} spinner(s), pids {hog_record['pids']}, "
                             f"{hog_record['cpu_s']:.1f} CPU s over {hog_record['held_s']:.1f} s\n")
    if save_error:
        sys.stderr.write(f"flightstack fly: error: {save_error}\n")
        return EXIT_FAILURE
    return EXIT_SUCCESS if result.success else EXIT_FAILURE

"""`flightstack run --config FILE`: the onboard process (what runs on the Jetson, usually under systemd).

Exit codes: 0 mission done or stopped cleanly, 1 mission failed (arm/takeoff/landing timeout, time limit),
2 invalid config or mission file, 3 the pilot took over (we stopped commanding), 4 could not start (link,
planner, obstacle bus).
"""

from __future__ import annotations

import argparse
import logging
import sys

logger = logging.getLogger(__name__)

EXIT_CONFIG = 2
EXIT_START = 4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE", help="onboard TOML config "
                        "(see deploy/jetson/flightstack.toml for every key and its default)")
    parser.add_argument("--check", action="store_true", help="validate the config and the mission file, then exit")
    parser.add_argument("--print-config", action="store_true", help="print the effective config as TOML and exit")


def run(args: argparse.Namespace) -> int:
    from flightstack.onboard.config import ConfigError, dumps_config, load_config
    from flightstack.onboard.mission import MissionError, load_mission

    try:
        cfg = load_config(args.config)
        if args.print_config:
            sys.stdout.write(dumps_config(cfg))
            return 0
        mission = load_mission(cfg.resolve_path(cfg.mission.file))
    except (ConfigError, MissionError) as exc:
        sys.stderr.write(f"flightstack run: {exc}\n")
        return EXIT_CONFIG
    if args.check:
        sys.stdout.write(f"config {args.config}: ok; mission {mission.name!r}: {len(mission.reference.t_s)} reference "
                         f"samples, {len(mission.obstacles)} obstacles\n")
        return 0
    if not logging.getLogger().handlers or logging.getLogger().level > logging.INFO:
        logging.getLogger("flightstack").setLevel(logging.INFO)
    from flightstack.onboard.loop import OnboardProcess

    try:
        proc = OnboardProcess(cfg, mission=mission)
    except Exception as exc:  # noqa: BLE001 - planner construction: report in plain words
        sys.stderr.write(f"flightstack run: cannot create planner {cfg.planner.name!r} with options "
                         f"{cfg.planner.options}: {type(exc).__name__}: {exc}\n")
        return EXIT_CONFIG if isinstance(exc, (ValueError, TypeError)) else EXIT_START
    proc.install_signal_handlers()
    # The setpoint streamer must get the GIL promptly while the planner runs Python code: hand it over
    # more often than the 5 ms default.
    sys.setswitchinterval(0.001)
    try:
        code = proc.run()
    except Exception as exc:  # noqa: BLE001 - the link or the bus could not be opened: say so in plain words
        sys.stderr.write(f"flightstack run: cannot start: {type(exc).__name__}: {exc}\n")
        return EXIT_START
    sys.stderr.write(f"flightstack run: {proc.sm.outcome or 'ended'} (exit {code})\n")
    return code

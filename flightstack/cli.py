"""`flightstack` command line: dispatches subcommands to `flightstack.commands.<name>`.

Each command module exposes ``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported
lazily so that ``flightstack --help`` stays fast and a command's heavy dependencies load only when used.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("flightstack.commands.demo", "check a quadrotor against obstacles and solve a batch of dual QPs"),
    "fly": ("flightstack.commands.fly", "one in-process closed-loop flight (lockstep simulation)"),
    "bench": ("flightstack.commands.bench", "benchmarks (e.g. `bench paper`)"),
    "sitl": ("flightstack.commands.sitl", "full simulated flight: mock autopilot + perception + onboard"),
    "sim-autopilot": ("flightstack.commands.sim_autopilot", "run the mock PX4 autopilot (MAVLink/UDP)"),
    "perception": ("flightstack.commands.perception", "run the simulated perception (Zenoh publisher)"),
    "run": ("flightstack.commands.run", "the onboard process (`run --config FILE`)"),
    "doctor": ("flightstack.commands.doctor", "check torch/CUDA, MAVLink link, Zenoh and config"),
}


def _available() -> dict[str, str]:
    out = {}
    for name, (mod, helptext) in COMMANDS.items():
        if importlib.util.find_spec(mod) is not None:
            out[name] = helptext
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flightstack", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, helptext in _available().items():
        p = sub.add_parser(name, help=helptext, description=helptext)
        module = importlib.import_module(COMMANDS[name][0])
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:

    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return 2
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

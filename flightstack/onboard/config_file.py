"""The documented onboard config file, generated from the field metadata of :mod:`flightstack.onboard.config`.

``deploy/jetson/flightstack.toml`` is :func:`documented_toml` of :func:`~flightstack.onboard.config.deployed_config`:
every key with its doc line, then ``[unit; range; default]``, then the deployed value; a few sections carry a note.
Regenerate it after changing a field: ``python -m flightstack.onboard.config_file --write
deploy/jetson/flightstack.toml`` (``--check FILE`` exits 1 when the file differs; a test checks the committed one).
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

from flightstack.onboard.config import SECTIONS, OnboardConfig, deployed_config
from flightstack.params import param_table, toml_value

__all__ = ["DEPLOYED_PATH", "HEADER", "SECTION_NOTES", "documented_toml", "main"]

DEPLOYED_PATH = Path("deploy") / "jetson" / "flightstack.toml"  # in the repository
WIDTH = 118

HEADER = """\
flightstack onboard configuration (`flightstack run --config /etc/flightstack/flightstack.toml`).

Generated from the field metadata in flightstack/onboard/config.py (`python -m flightstack.onboard.config_file
--write deploy/jetson/flightstack.toml`): change the metadata, not this file; a test checks that they agree.
Every key is listed with the value deployed, which is its default except planner.options (see [planner]).
Each key's comment says what it does, then [unit; range; default]. Delete what you do not change, or keep the
file as a record. Unknown keys, wrong types and out-of-range values are rejected at start-up with a message
naming the key. Relative paths are relative to this file's folder."""

SECTION_NOTES: dict[str, str] = {
    "mission": "LAND descends straight down: with land_check_clear the column below is checked for obstacles (plus "
               "land_clearance_m around the body); if it is blocked, the vehicle flies at its altitude to the nearest "
               "clear spot within land_search_radius_m (the straight transit checked too), waits there (within "
               "land_relocate_tolerance_m), then lands. After land_relocate_timeout_s it lands where it is, reported; "
               "no clear spot: it lands in place, reported.",
    "planner": "Deployed: options = { budget_s = 0.06 }, scale_admm's compute budget per plan, what every SITL flight "
               "and committed result flew (until issue 16 this file kept the planner's built-in 0.08 s, a setting no "
               "test flew; it leaves the 0.1 s loop little slack). Keep the budget well inside the loop period. Every "
               "planner follows the mission reference from at most reference_lead_s (default 0.5 s) ahead of the "
               "vehicle's projection onto it, so it never sprints to catch up after a detour (TOML has no None: a "
               "large lead, e.g. reference_lead_s = 1e9, is the paper's time-indexed tracking).",
    "fleet": "With avoid_vehicles, every other vehicle is a box (the half sizes below, axis-aligned around its "
             "centre) moving along its latest published plan (constant velocity past the plan's end); without a fresh "
             "plan, its latest state moving at its velocity.",
    "failsafe": "Braking: a stop request at brake_min_speed_mps or faster first brakes on the planner (around "
                "obstacles; the reference holds the vehicle's position, re-anchored every tick) until the speed is "
                "below brake_settle_speed_mps (or for brake_timeout_s at most); then the hold starts where the vehicle "
                "is. A bare hold at speed overshoots: 1.3 m from 2.9 m/s in a SITL wall flight, into the wall. "
                "Link-loss guard: after a link loss the autopilot flies the last setpoint until its offboard-loss "
                "failsafe (PX4 COM_OF_LOSS_T), and a held setpoint with velocity feed-forward v drifts about v/K_p "
                "past its position; where that drift would reach an obstacle, the streamed feed-forward is cut to "
                "1/2, 1/4 or 0 for that part of the plan. A link loss at speed is not covered.",
}


def _comment(text: str) -> list[str]:
    return [("# " + line).rstrip() for line in textwrap.wrap(text, WIDTH - 2, break_on_hyphens=False)]


def _key_comment(row: dict) -> str:
    facts = [x for x in (row["unit"], row["range"]) if x]
    facts.append(f"default {toml_value(row['default'])}")
    doc = row["doc"].rstrip(".")
    return (doc + " " if doc else "") + "[" + "; ".join(facts) + "]"


def documented_toml(cfg: OnboardConfig | None = None) -> str:
    """``cfg`` (default :func:`deployed_config`) as a TOML file documenting every key (see the module docstring);
    parses back to ``cfg``."""
    cfg = deployed_config() if cfg is None else cfg
    lines = _comment_block(HEADER)
    for name, cls in SECTIONS.items():
        section = getattr(cfg, name)
        lines += ["", f"[{name}]"]
        if name in SECTION_NOTES:
            lines += [*_comment(SECTION_NOTES[name]), "#"]
        for row in param_table(cls):
            lines += _comment(_key_comment(row))
            lines.append(f"{row['name']} = {toml_value(getattr(section, row['name']))}")
    return "\n".join(lines) + "\n"


def _comment_block(text: str) -> list[str]:
    return [("# " + line).rstrip() if line else "#" for line in text.splitlines()]


def main(argv: list[str] | None = None) -> int:
    """``--write PATH`` writes the deployed file, ``--check PATH`` compares (exit 1 on a difference), no option
    prints it."""
    ap = argparse.ArgumentParser(prog="python -m flightstack.onboard.config_file", description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--write", metavar="PATH", help="write the documented deployed config to PATH")
    g.add_argument("--check", metavar="PATH", help="exit 1 when PATH differs from the generated text")
    args = ap.parse_args(argv)
    text = documented_toml()
    if args.write:
        Path(args.write).write_text(text, encoding="utf-8")
        return 0
    if args.check:
        ok = Path(args.check).read_text(encoding="utf-8") == text
        if not ok:
            sys.stderr.write(f"{args.check} differs from the generated config: run with --write {args.check}\n")
        return 0 if ok else 1
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

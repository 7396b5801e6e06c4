"""Every collision in a committed run is attributed in its record (issue 18): the lockstep trials and SITL batch
lines (``collision_cause``), the CPU-hog wall runs, the fleet runs (``separation.contact_cause`` where the bodies
touched) and the real PX4 flights (``outcome.collision_cause``), everywhere under tools/results/."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "tools" / "results"
# sim.collision_cause's causes; sitl.result.plan_in_force_at's (fleet contacts, backfilled hog runs): accepted
# plan / fallback / hold
CAUSES = ("hold", "accepted plan predicted it", "fallback predicted it", "tracking error on an accepted plan",
          "tracking error on a fallback", "estimate error", "accepted plan", "fallback")


def _rows(path: Path) -> Iterator[dict[str, Any]]:
    text = path.read_text()
    if path.suffix == ".jsonl":
        for line in text.splitlines():
            if line.strip():
                yield json.loads(line)
        return
    data = json.loads(text)
    for row in data if isinstance(data, list) else [data]:
        if isinstance(row, dict):
            yield row


def _contacts(row: dict[str, Any]) -> Iterator[tuple[str, Any]]:
    """(what, its cause) for each contact the record reports."""
    if row.get("collision") is True:  # lockstep trial, SITL batch line, hog wall run
        yield "collision", row.get("collision_cause")
    sep = row.get("separation")
    if isinstance(sep, dict) and sep.get("bodies_touched"):  # fleet run
        yield "fleet contact", sep.get("contact_cause")
    rec = row.get("record")
    out = rec.get("outcome") if isinstance(rec, dict) else None
    if isinstance(out, dict) and out.get("collision_by_truth"):  # real PX4 flight (make_table's flights.json)
        yield "PX4 collision by truth", out.get("collision_cause")


def _cause_names(cause: Any) -> list[str]:
    if isinstance(cause, dict) and "cause" in cause:
        return [str(cause["cause"])]
    if isinstance(cause, dict):  # fleet: per vehicle
        return [str(c.get("cause")) for c in cause.values() if isinstance(c, dict)]
    return []


def test_every_committed_collision_has_a_cause() -> None:
    files = sorted(p for p in RESULTS.rglob("*") if p.suffix in (".jsonl", ".json"))
    assert files, RESULTS
    seen, missing = 0, []
    for f in files:
        for row in _rows(f):
            for what, cause in _contacts(row):
                seen += 1
                names = _cause_names(cause)
                if not names or not all(n in CAUSES for n in names):
                    missing.append(f"{f.relative_to(RESULTS)}: {what} (seed/run {row.get('seed', row.get('run'))}): "
                                   f"cause {cause!r}")
    assert not missing, "\n".join(missing)
    assert seen > 0  # the scan finds the committed contacts (the Fig. 2 case's two, at least)

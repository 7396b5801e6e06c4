"""The output side shared by `flightstack sitl`, its batch (``--seeds``) and its fleet (``--fleet``) modes: the run
folder, the result JSON, the exit code."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

EXIT_SUCCESS, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def work_dir(args: argparse.Namespace, name: str) -> tuple[Path, str | None]:
    """The run folder: ``--save DIR``/``name``, else a new temporary folder (returned too, to clean up)."""
    if args.save:
        return Path(args.save) / name, None
    tmp = tempfile.mkdtemp(prefix=f"flightstack-{name}-")
    return Path(tmp), tmp


def print_result(args: argparse.Namespace, result: dict[str, Any], text: str, saved: str) -> None:
    """Write ``--result-json``; print the result as JSON (``--json``) or ``text``, its problems and ``saved``."""
    if args.result_json:
        Path(args.result_json).write_text(json.dumps(result, indent=1, default=json_default))
    if args.json:
        print(json.dumps(result, default=json_default))
        return
    print(text)
    for p in result["problems"]:
        print(f"  problem: {p}")
    if saved:
        print(saved)


def finish(tmp: str | None, success: bool) -> int:
    """Remove the temporary run folder ``tmp`` after a success (else say where its logs are); the exit code."""
    if tmp is not None and success:
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp is not None:
        print(f"  logs kept in {tmp}")
    return EXIT_SUCCESS if success else EXIT_FAILURE


def json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def say(line: str) -> None:
    """A progress line, at once (the phases of a flight)."""
    print(line, flush=True)

"""`flightstack sitl --seeds`: a batch of full SITL flights, resumable, with a summary (flightstack.sitl.batch).

The end-to-end test flies two real-time `wall` flights (the mock autopilot, perception and onboard processes on
127.0.0.1), interrupts the batch after the first and resumes it.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightstack.cli import main
from flightstack.sitl.batch import batch_markdown, parse_seeds, summarize_batch
from flightstack.sitl.processes import free_port

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("text", "seeds"), [("0-3", [0, 1, 2, 3]), ("7", [7]), ("1,4,9-11", [1, 4, 9, 10, 11]),
                                             ("2-3,3,1", [2, 3, 1]), (" 5 , 6 ", [5, 6])])
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["", "a", "3-1", "-2", "1-", "1,,2", "0-20000", "1.5"])
def test_parse_seeds_rejects_bad_specs(text):
    with pytest.raises(ValueError, match="--seeds"):
        parse_seeds(text)


def _rec(seed: int, success: bool, **kw) -> dict:
    rec = {"seed": seed, "success": success, "failure": None if success else "goal not reached",
           "collision": False, "collision_event": None, "reached_goal": success, "landed": True,
           "nav_time_s": 20.0 + seed if success else None, "cost": 100.0 * (seed + 1) if success else None,
           "loop_iterations": 300, "deadline_misses": seed, "max_setpoint_gap_s": 0.05 + 0.01 * seed,
           "solve_median_s": 0.01, "solve_p95_s": 0.03 + 0.001 * seed, "solve_max_s": 0.06, "wall_s": 40.0}
    rec.update(kw)
    return rec


def test_summary_counts_and_the_table():
    recs = [_rec(0, True), _rec(1, False), _rec(2, False, collision=True, reached_goal=False,
                                                  failure="collision at 3.00 s (rotor_front_left vs wall)"),
            _rec(3, True)]
    s = summarize_batch(recs)
    assert (s["flights"], s["successes"], s["collisions"], s["goal_not_reached"]) == (4, 2, 1, 2)
    assert s["success_rate"] == pytest.approx(0.5)
    assert s["failed_seeds"] == [1, 2]
    assert s["nav_time_s"] == {"min": 20.0, "max": 23.0, "mean": 21.5}  # successful flights only
    assert s["cost"]["max"] == pytest.approx(400.0)
    assert (s["loop_ticks"], s["deadline_misses"]) == (1200, 6)
    assert s["max_setpoint_gap_s"] == pytest.approx(0.08)
    md = batch_markdown(s, recs, "t")
    assert "2 of 4 flights succeeded (50 %): 1 collisions" in md
    assert "| 2 | FAILED: collision at 3.00 s (rotor_front_left vs wall) |" in md
    assert md.count("\n| ") == 5  # header + 4 flights
    empty = summarize_batch([])
    assert empty["success_rate"] is None and empty["nav_time_s"]["mean"] is None


def test_a_batch_line_carries_the_collision_cause():
    """Issue 18: every collision in a committed run is attributed in its record, the batch line included."""
    from flightstack.sitl.batch import flight_record

    cause = {"cause": "tracking error on an accepted plan", "tracking_error_m": 0.3}
    res = {"success": False, "collision": True, "reached_goal": False, "landed": True, "collision_cause": cause,
           "collision_event": {"t_s": 3.0, "part_name": "rotor_front_left", "obstacle_name": "wall"}}
    line = flight_record(2, res, Path("seed_0002"))
    assert line["collision_cause"] == cause and line["failure"].startswith("collision at 3.00 s")
    clean = flight_record(1, {"success": True, "reached_goal": True, "landed": True}, Path("s"))
    assert clean["collision_cause"] is None


@pytest.mark.parametrize(("argv", "msg"), [
    (["--seeds", "0-1"], "no --save"),
    (["--seeds", "0-1", "--seed", "3", "--save", "{tmp}"], "--seed"),
    (["--seeds", "0-1", "--fleet", "crossing", "--save", "{tmp}"], "--fleet"),
    (["--seeds", "4-2", "--save", "{tmp}"], "0 <= A <= B"),
    (["--resume", "--save", "{tmp}"], "only with --seeds"),
    (["--seed", "-1"], "--seed"),
])
def test_batch_usage_errors(argv, msg, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path / "b")) for a in argv]
    assert main(["sitl", "--headless", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and "error" in err
    assert not (tmp_path / "b").exists()  # nothing flown, nothing written


def _wait_for(pred, timeout_s: float, proc: subprocess.Popen) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        if proc.poll() is not None:
            return pred()
        time.sleep(0.2)
    return False


def _lines(path: Path) -> list[dict]:
    return [json.loads(s) for s in path.read_text().splitlines() if s.strip()] if path.exists() else []


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(480)
def test_batch_flies_each_seed_survives_an_interrupt_and_resumes(tmp_path, headless_cli_env):
    out = tmp_path / "batch"
    port = free_port(socket.SOCK_STREAM)  # both flights' Zenoh hub on the same port, one after the other
    base = [sys.executable, "-m", "flightstack.cli", "sitl", "--scenario", "wall", "--seeds", "0-1", "--save",
            str(out), "--headless", "--zenoh-port", str(port), "--planner-option", "budget_s=0.06"]

    def run(extra: list[str], interrupt_after: int | None = None) -> subprocess.CompletedProcess:
        so, se = tmp_path / f"o{len(extra)}.txt", tmp_path / f"e{len(extra)}.txt"
        with open(so, "w") as fo, open(se, "w") as fe:
            proc = subprocess.Popen(base + extra, stdout=fo, stderr=fe, text=True, env=headless_cli_env, cwd=REPO)
            try:
                if interrupt_after is not None:
                    assert _wait_for(lambda: len(_lines(out / "batch.jsonl")) >= interrupt_after, 200.0, proc), \
                        se.read_text()[-3000:]
                    time.sleep(1.0)  # the next flight is starting its processes
                    proc.send_signal(signal.SIGINT)
                proc.wait(timeout=240)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=10)
        return subprocess.CompletedProcess(proc.args, proc.returncode, so.read_text(), se.read_text())

    p = run([], interrupt_after=1)
    assert p.returncode == 1, p.stdout + p.stderr[-3000:]
    assert "interrupted" in p.stdout and "--resume" in p.stdout
    recs = _lines(out / "batch.jsonl")
    assert [r["seed"] for r in recs] == [0]  # the interrupted flight left no record
    summary = json.loads((out / "batch_summary.json").read_text())
    assert summary["summary"]["flights"] == 1 and summary["options"]["seeds"] == [0, 1]
    assert summary["machine"]
    first = (out / "seed_0000" / "flight.json").stat().st_mtime_ns

    again = run(["--planner-option", "budget_s=0.07", "--resume"])  # other options: refused
    assert again.returncode == 2 and "planner_options" in again.stderr, again.stderr[-2000:]
    fresh = run([])  # an existing batch without --resume: refused
    assert fresh.returncode == 2 and "--resume" in fresh.stderr

    p = run(["--resume"])
    recs = _lines(out / "batch.jsonl")
    assert [r["seed"] for r in recs] == [0, 1], p.stdout + p.stderr[-3000:]
    assert (out / "seed_0000" / "flight.json").stat().st_mtime_ns == first  # seed 0 was not flown again
    assert "1 of 2 seeds already flown" in p.stdout
    s = json.loads((out / "batch_summary.json").read_text())["summary"]
    assert s["flights"] == 2 and s["successes"] == sum(r["success"] for r in recs)
    assert p.returncode == (0 if s["successes"] == 2 else 1)
    assert "| 0 |" in (out / "batch.md").read_text() and "| 1 |" in (out / "batch.md").read_text()
    from sim.flight_io import recheck

    for r in recs:
        d = Path(r["flight_dir"])
        assert (d / "sitl" / "flight.rrd").is_file() and (d / "world.json").is_file()
        assert recheck(d).collision == r["collision"]  # the record agrees with an independent re-check
        assert r["loop_iterations"] > 50 and r["max_setpoint_gap_s"] is not None
    # the runner's job is to fly and record, not the planner's success (test_sitl_cli_wall_takeoff_track_avoid_land
    # asserts that): one CI run's seed 1 stalled on top of the wall for 8 s and timed out (a planner local minimum,
    # noted on issue 4). At least one flight reaches the goal, and every failure is recorded with its reason.
    assert s["successes"] >= 1 and all(r["success"] or r["failure"] for r in recs), [r["failure"] for r in recs]

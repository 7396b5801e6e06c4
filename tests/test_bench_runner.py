"""The benchmark runner: real lockstep flights, well-formed outputs, and a resume after a real interruption
(the CLI process is killed while trials are running; --resume completes without redoing finished trials)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.bench import BenchError, load_results, run_benchmark, summarize, table_markdown, write_outputs

ROOT = Path(__file__).resolve().parents[1]


def _cli(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "flightstack.cli", "bench", "paper", "--scenario", "wall", "--trials", "3",
            "--methods", "proposed", "--max-time", "2.5", "--out", str(out), "--workers", "1", "--no-progress",
            *extra]


def _env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "cfg"), "XDG_DATA_HOME": str(tmp_path / "d"),
                "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"})
    return env


@pytest.mark.slow
def test_bench_cli_survives_a_kill_and_resumes(tmp_path):
    out = tmp_path / "run"
    env = _env(tmp_path)
    proc = subprocess.Popen(_cli(out, "--save-trajectories", "--no-plots"), cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = out / "results.jsonl"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if results.exists() and results.read_text().count("\n") >= 1:
                break
            time.sleep(0.1)
    finally:
        proc.kill()  # interrupted in the middle of the second trial
        proc.wait(timeout=10)
    first = results.read_text().splitlines()
    assert 1 <= len(first) <= 2, "the kill should land after the first trial"
    first_rec = json.loads(first[0])
    assert first_rec["seed"] == 0 and first_rec["method"] == "proposed"

    done = subprocess.run(_cli(out, "--resume", "--save-trajectories"), cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = results.read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    assert sorted((r["seed"], r["method"]) for r in recs) == [(0, "proposed"), (1, "proposed"), (2, "proposed")]
    assert lines[: len(first)] == first  # finished trials were kept as they were, not redone
    for r in recs:
        for key in ("seed", "method", "success", "collision", "reached_goal", "nav_time_s", "cost", "compute",
                    "solve_times_s", "plan_n_obstacles", "outcome"):
            assert key in r, key
        assert r["outcome"] in ("success", "collision", "timeout")
        assert r["compute"]["n"] == len(r["solve_times_s"]) == len(r["plan_n_obstacles"]) > 0
        assert r["flight_time_s"] <= 2.5 + 1e-9
        assert (Path(r["saved"]) / "trajectory.npz").exists() and (Path(r["saved"]) / "world.json").exists()
    summary = json.loads((out / "summary.json").read_text())
    s = summary["methods"]["proposed"]
    assert s["trials"] == 3 and summary["common_seeds"] == [0, 1, 2]
    assert s["compute_per_loop"]["n"] == sum(r["compute"]["n"] for r in recs)
    assert "machine" in summary and summary["run"]["compute_scale"] == 1.0
    rc = summary["collision_recheck"]  # outcomes re-derived from the saved files alone
    assert rc["checked"] == 3 and rc["agree"] == 3 and rc["disagree"] == []
    table = (out / "table.md").read_text()
    assert "| Proposed | 3 |" in table
    assert (out / "fig4a_compute_vs_obstacles.png").stat().st_size > 1000
    assert (out / "fig2_trajectories.png").stat().st_size > 1000


def test_run_benchmark_refuses_to_overwrite_and_resume_skips(tmp_path):
    out = tmp_path / "r"
    recs = run_benchmark(out, methods=["proposed"], seeds=[5], scenario="wall", max_time_s=0.5, progress=False)
    assert len(recs) == 1 and recs[0]["seed"] == 5 and recs[0]["outcome"] in ("timeout", "success", "collision")
    with pytest.raises(BenchError, match="resume"):
        run_benchmark(out, methods=["proposed"], seeds=[5], scenario="wall", max_time_s=0.5, progress=False)
    seen = []
    again = run_benchmark(out, methods=["proposed"], seeds=[5], scenario="wall", max_time_s=0.5, progress=False,
                          resume=True, on_record=seen.append)
    assert seen == [] and len(again) == 1
    # a torn last line (crash while writing) is ignored and the trial is not lost
    with (out / "results.jsonl").open("a") as f:
        f.write('{"seed": 6, "meth')
    assert len(load_results(out)) == 1
    with pytest.raises(BenchError, match="unknown method"):
        run_benchmark(tmp_path / "x", methods=["teleport"], seeds=[0], progress=False)


def test_summary_matches_the_records(tmp_path):
    base = {"collision": False, "timeout": False, "reached_goal": True, "outcome": "success", "success": True}
    recs = [
        {**base, "seed": 0, "method": "rda", "nav_time_s": 27.0, "cost": 400.0, "solve_times_s": [0.2, 0.4]},
        {**base, "seed": 1, "method": "rda", "nav_time_s": 29.0, "cost": 500.0, "solve_times_s": [0.1]},
        {**base, "seed": 2, "method": "rda", "success": False, "collision": True, "outcome": "collision",
         "reached_goal": False, "nav_time_s": None, "cost": 10.0, "solve_times_s": [1.0]},
        {"seed": 3, "method": "rda", "outcome": "error", "success": False},
    ]
    s = summarize(recs)["methods"]["rda"]
    assert s["trials"] == 3 and s["errors"] == 1 and s["collisions"] == 1
    assert s["success_rate"] == pytest.approx(2 / 3)
    assert s["nav_time_s"] == {"min": 27.0, "max": 29.0, "mean": 28.0}
    assert s["cost"] == {"min": 400.0, "max": 500.0, "mean": 450.0}  # successful trials only
    assert s["compute_per_loop"]["median_s"] == pytest.approx(0.3)
    assert s["compute_per_loop"]["max_s"] == 1.0
    assert "| RDA | 3 | 67% | 27.0s | 29.0s | 28.0s | 400.0 | 500.0 | 450.0 | 1 | 0 |" in table_markdown(
        summarize(recs))
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    out = write_outputs(tmp_path)
    assert out["methods"]["rda"]["trials"] == 3 and (tmp_path / "table.md").exists()


def test_bench_cpu_hog_recorded_in_run_json(tmp_path):
    """``cpu_hog=1``: a real spinner for the whole run, stopped at the end; its pids and CPU seconds in run.json."""
    recs = run_benchmark(tmp_path / "hog", methods=["proposed"], seeds=[0], scenario="wall", max_time_s=1.0,
                         progress=False, cpu_hog=1)
    assert len(recs) == 1 and recs[0]["outcome"] in ("success", "collision", "timeout")
    hog = json.loads((tmp_path / "hog" / "run.json").read_text())["cpu_hog"]
    assert hog["n_cores"] == 1 and len(hog["pids"]) == 1 and hog["cpu_s"] > 0.0 and hog["held_s"] > 0.0, hog
    assert not os.path.exists(f"/proc/{hog['pids'][0]}")
    with pytest.raises(BenchError, match="cpu_hog"):
        run_benchmark(tmp_path / "bad", methods=["proposed"], seeds=[0], scenario="wall", progress=False,
                      cpu_hog=999)


def test_bench_cli_planner_options_per_method(tmp_path):
    """``--planner-option METHOD.KEY=VALUE`` reaches that method's planner and run.json; a bad key, value or method
    is refused before any trial runs, naming it; a resume with other options is refused."""
    out = tmp_path / "opts"
    p = subprocess.run(_cli(out, "--trials", "1", "--no-plots", "--planner-option", "proposed.supervision=bare",
                            "--planner-option", "proposed.budget_s=0.5"),
                       capture_output=True, text=True, env=_env(tmp_path), cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["planner_options"] == {"proposed": {"supervision": "bare", "budget_s": 0.5}}
    rec = load_results(out)[0]
    assert rec["method"] == "proposed" and rec["outcome"] in ("timeout", "success", "collision")
    for bad, msg in (("proposed.supervision=loose", "supervision"), ("rda.penalties=paper", "not in --methods"),
                     ("teleport.x=1", "METHOD.KEY=VALUE"), ("proposed.no_such_option=1", "no_such_option")):
        q = subprocess.run(_cli(tmp_path / "bad", "--planner-option", bad), capture_output=True, text=True,
                           env=_env(tmp_path), cwd=ROOT, timeout=120)
        assert q.returncode == 2 and msg in q.stderr, (bad, q.stderr)
        assert not (tmp_path / "bad" / "results.jsonl").exists()
    with pytest.raises(BenchError, match="planner_options"):
        run_benchmark(out, methods=["proposed"], seeds=[0], scenario="wall", max_time_s=2.5, progress=False,
                      resume=True, planner_options={"proposed": {"budget_s": 0.2}})

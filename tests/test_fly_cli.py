"""`flightstack fly`: argument validation, messages, exit codes, JSON output and --save."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from flightstack.cli import main
from flightstack.commands import fly as fly_cmd
from sim.flight_io import load_flight, recheck


def _run(argv, capsys):
    code = main(["fly", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_help_lists_scenarios(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fly", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for word in ("--scenario", "--seed", "--planner", "--compute-scale", "--save", "--max-time", "--json"):
        assert word in text
    assert "paper, wall, gap, corridor" in text


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--scenario", "forest"], "--scenario: unknown scenario 'forest'; valid: paper, wall, gap, corridor"),
        (["--compute-scale", "-1"], "--compute-scale: expected a finite number >= 0, got -1.0"),
        (["--compute-scale", "nan"], "--compute-scale: expected a finite number >= 0, got nan"),
        (["--max-time", "0"], "--max-time: expected a positive number of seconds, got 0.0"),
        (["--seed", "-3"], "--seed: expected an integer >= 0, got -3"),
        (["--planner-period", "-0.1"], "--planner-period: expected a positive number"),
        (["--planner-option", "novalue"], "--planner-option: expected KEY=VALUE, got 'novalue'"),
    ],
)
def test_invalid_arguments_exit_2_with_message(argv, needle, capsys):
    code, out, err = _run(argv, capsys)
    assert code == 2
    assert needle in err
    assert out == ""


def test_non_integer_seed_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fly", "--seed", "1.5"])
    assert exc.value.code == 2
    assert "expected an integer, got '1.5'" in capsys.readouterr().err


def test_entry_point_subprocess_exit_code(tmp_path):
    env = dict(os.environ, HOME=str(tmp_path))
    proc = subprocess.run([sys.executable, "-m", "flightstack.cli", "fly", "--scenario", "nope"], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "valid: paper, wall, gap, corridor" in proc.stderr


# ------------------------------------------------------------------------------------------------- with the planner
def _need_registry():
    return pytest.importorskip("flightstack.planners.registry", reason="planner registry not available yet")


def test_unknown_planner_lists_valid_names(capsys):
    _need_registry()
    code, _, err = _run(["--scenario", "wall", "--planner", "teleport"], capsys)
    assert code == 2
    assert "teleport" in err and "scale_admm" in err


def test_unknown_planner_option_exit_2(capsys):
    _need_registry()
    code, _, err = _run(["--scenario", "wall", "--planner", "proposed", "--planner-option", "nonsense=3"], capsys)
    assert code == 2
    assert "--planner-option" in err and "nonsense" in err


def test_timeout_exit_1_json_and_save(tmp_path, capsys):
    _need_registry()
    out_dir = tmp_path / "flight"
    code, out, _ = _run(["--scenario", "gap", "--max-time", "0.5", "--json", "--save", str(out_dir)], capsys)
    assert code == 1
    d = json.loads(out)
    assert d["outcome"] == "timeout" and d["metrics"]["success"] is False
    assert d["scenario"] == "gap" and d["planner"] == "scale_admm" and d["saved_to"] == str(out_dir)
    assert d["config"]["compute_scale"] == 1.0
    f = load_flight(out_dir)
    assert f["outcome"] == "timeout" and len(f["solve_times_s"]) == f["metrics"]["n_plans"] >= 1
    assert not recheck(out_dir).collision


def test_rrd_recording_and_unwritable_save(tmp_path, capsys):
    _need_registry()
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    rrd = tmp_path / "flight.rrd"
    code, out, err = _run(["--scenario", "wall", "--max-time", "0.3", "--compute-scale", "0", "--rrd", str(rrd),
                           "--save", str(blocker / "sub")], capsys)
    assert code == 1
    assert "--save: cannot write the flight to" in err and "TIMEOUT" in out
    assert rrd.is_file() and rrd.stat().st_size > 0


def test_human_summary(capsys):
    _need_registry()
    code, out, _ = _run(["--scenario", "wall", "--max-time", "0.3", "--compute-scale", "0"], capsys)
    assert code == 1
    assert "wall seed 0 planner scale_admm: TIMEOUT" in out and "solve time median" in out


@pytest.mark.slow
def test_success_exit_0(capsys):
    _need_registry()
    # compute budgets that never bind (iteration caps decide), so that the outcome does not depend on the load
    opts = ["--planner-option", "budget_s=30", "--planner-option", "escape_budget_s=30"]
    code, out, _ = _run(["--scenario", "gap", "--planner", "scale_admm", "--compute-scale", "0", *opts], capsys)
    assert code == 0, out
    assert "SUCCESS" in out


def test_planner_names_is_a_list():
    assert isinstance(fly_cmd.planner_names(), list)


def test_cpu_hog_held_for_the_flight_and_recorded(tmp_path, capsys):
    """`fly --cpu-hog 1`: a real spinner ran during the flight (its CPU seconds grew), it is gone afterwards, and
    its pids and CPU time are in the JSON output and DIR/cpu_hog.json."""
    _need_registry()
    out_dir = tmp_path / "flight"
    code, out, _ = _run(["--scenario", "gap", "--max-time", "1.0", "--json", "--save", str(out_dir),
                         "--cpu-hog", "1"], capsys)
    assert code == 1  # the 1 s limit: a timeout, whatever the hog
    hog = json.loads(out)["cpu_hog"]
    assert hog["n_cores"] == 1 and len(hog["pids"]) == 1 and hog["cpu_s"] > 0.0, hog
    assert json.loads((out_dir / "cpu_hog.json").read_text()) == hog
    assert not os.path.exists(f"/proc/{hog['pids'][0]}")
    assert not recheck(out_dir).collision


@pytest.mark.parametrize("n", ["-1", "999"])
def test_cpu_hog_bad_count_exit_2(n, capsys):
    code, _, err = _run(["--scenario", "wall", "--cpu-hog", n], capsys)
    assert code == 2 and "--cpu-hog" in err and "n_cores" in err, err

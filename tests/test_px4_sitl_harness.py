"""`flightstack sitl --autopilot px4-sitl`: the SITL harness with real PX4 SIH (flightstack.sitl.px4).

The missing-PX4 tests run everywhere (CI has no PX4). The ``px4`` flight needs the px4-sitl kit's build
(``PX4_SITL_DIR``) and is skipped with the reason otherwise; it is one real-time wall flight (~90 s with PX4's boot).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightstack.sitl.px4 import run_px4_sitl, shifted_scenario
from sim.px4_sih import Px4SitlMissing, px4_sitl_dir
from sim.world import make_scenario

REPO = Path(__file__).resolve().parents[1]


def _cli(args: list[str], env: dict[str, str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flightstack.cli", "sitl", *args], cwd=REPO, env=env, text=True,
                          capture_output=True, timeout=timeout_s)


def test_without_px4_the_cli_fails_at_once_naming_px4_sitl_dir_and_the_kit(tmp_path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "PX4_SITL_DIR"}
    r = _cli(["--autopilot", "px4-sitl", "--scenario", "wall", "--headless", "--save", str(tmp_path / "out")], env,
             60.0)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "PX4_SITL_DIR is not set" in r.stderr and "px4-sitl kit" in r.stderr and "build.sh" in r.stderr
    assert not (tmp_path / "out").exists()  # nothing started, nothing written
    r = _cli(["--autopilot", "px4-sitl", "--px4-sitl-dir", str(tmp_path / "nowhere"), "--headless"], env, 60.0)
    assert r.returncode == 2 and "no such directory" in r.stderr and "PX4_SITL_DIR" in r.stderr, r.stderr
    r = _cli(["--autopilot", "px4-sitl", "--fault", "sigterm@2", "--headless"], env, 60.0)
    assert r.returncode == 2 and "--fault is not supported with real PX4" in r.stderr, r.stderr


def test_run_px4_sitl_raises_before_starting_anything(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("PX4_SITL_DIR", raising=False)
    with pytest.raises(Px4SitlMissing, match=r"PX4_SITL_DIR is not set.*px4-sitl kit"):
        run_px4_sitl("wall", 0, planner="scale_admm", planner_options={}, overrides={}, work=tmp_path / "w",
                     timeout_s=10.0)
    with pytest.raises(ValueError, match=r"perception_frame: 'camera'"):
        run_px4_sitl("wall", 0, planner="scale_admm", planner_options={}, overrides={}, work=tmp_path / "w",
                     timeout_s=10.0, perception_frame="camera")
    assert not (tmp_path / "w").exists()


def test_shifted_scenario_moves_the_whole_world_into_the_local_frame() -> None:
    sc = make_scenario("wall", 0)
    d = np.array([0.1, -0.2, -0.6])
    loc = shifted_scenario(sc, d)
    np.testing.assert_allclose(loc.start_enu_m, sc.start_enu_m + d)
    np.testing.assert_allclose(loc.goal_enu_m, sc.goal_enu_m + d)
    np.testing.assert_allclose(loc.reference.pos_enu_m, sc.reference.pos_enu_m + d)
    np.testing.assert_allclose(loc.bounds_enu_m, sc.bounds_enu_m + d)
    for a, b in zip(loc.obstacles, sc.obstacles, strict=True):
        np.testing.assert_allclose(a.center, b.center + d)
        assert a.name == b.name
    np.testing.assert_allclose(sc.start_enu_m, make_scenario("wall", 0).start_enu_m)  # the original is unchanged


@pytest.mark.px4
@pytest.mark.slow
def test_real_px4_wall_flight_reaches_the_goal_and_lands_without_contact(tmp_path) -> None:
    try:
        px4_sitl_dir()
    except Px4SitlMissing as exc:
        pytest.skip(f"real PX4 SITL not available: {exc}")
    out = tmp_path / "wall"
    r = _cli(["--autopilot", "px4-sitl", "--scenario", "wall", "--headless", "--save", str(out), "--timeout", "150"],
             dict(os.environ), 240.0)
    rec = json.loads((out / "sitl" / "px4_record.json").read_text())
    assert (out / "sitl" / "px4" / "truth.npz").exists() and (out / "sitl" / "estimate.npz").exists()
    assert rec["px4"]["ulogs"] and (out / "sitl" / "px4" / "px4.log").exists()
    assert rec["perception_frame"] == "estimate" and rec["estimate_error"]["n_in_flight"] > 0
    o = rec["outcome"]
    assert not o["collision_by_truth"] and rec["ground_contact_in_flight"] is False, (o, rec["ground"])
    assert o["reached_goal_by_truth"] and o["landed_by_truth"], (o, r.stdout[-3000:])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]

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


def _udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_px4_estimate_asks_for_50_hz_and_converts_ned_to_enu() -> None:
    """Px4Estimate over real loopback UDP: it requests the two streams from "PX4" (a socket standing where PX4's
    GCS link listens) and turns LOCAL_POSITION_NED / ATTITUDE_QUATERNION (NED/FRD) into ENU / FLU."""
    import socket
    import time

    from pymavlink.dialects.v20 import common as mavlink2

    from flightstack.sitl.px4_estimate import Px4Estimate

    px4_port, listen = _udp_port(), _udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as px4:
        px4.bind(("127.0.0.1", px4_port))
        px4.settimeout(0.2)
        est = Px4Estimate(listen_port=listen, px4_port=px4_port)
        est.start()
        try:
            parser = mavlink2.MAVLink(None)
            asked: set[int] = set()
            t_end = time.monotonic() + 5.0
            while len(asked) < 2 and time.monotonic() < t_end:
                try:
                    data = px4.recv(65535)
                except TimeoutError:
                    continue
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                        assert m.param2 == pytest.approx(20000.0)
                        asked.add(int(m.param1))
            assert asked == {31, 32}
            assert est.latest() is None
            mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
            yaw = np.radians(30.0)  # NED yaw 30 deg (east of north) -> ENU yaw 60 deg
            q_ned = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            for _ in range(3):
                px4.sendto(mav.attitude_quaternion_encode(0, *q_ned, 0, 0, 0).pack(mav), ("127.0.0.1", listen))
                px4.sendto(mav.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0, 0, 0).pack(mav), ("127.0.0.1", listen))
                time.sleep(0.05)
            assert est.n_pos == 3 and est.n_att == 3
            got = est.latest()
            assert got is not None
            np.testing.assert_allclose(got[1], [2.0, 1.0, 3.0])
            from flightstack.rotations import yaw_from_quat

            assert float(yaw_from_quat(got[2])) == pytest.approx(np.radians(60.0), abs=1e-6)
            time.sleep(0.3)
            assert est.latest(max_age_s=0.2) is None  # too old
        finally:
            est.stop()

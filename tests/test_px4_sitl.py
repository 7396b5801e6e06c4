"""Real PX4 SITL (SIH) through sim.px4_sih: start, readiness, truth, an offboard flight, a clean stop.

The ``px4`` tests need the px4-sitl kit's build (``PX4_SITL_DIR``) and are skipped with the reason otherwise;
the first test (the missing-build error) runs everywhere. One PX4 boot for the module, < 1 min in all.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from sim.px4_link import Px4ApiLink
from sim.px4_sih import API_LISTEN_PORT, Px4Sih, Px4SitlMissing, px4_sitl_dir

CLIMB_M = 1.5


def test_missing_build_raises_naming_px4_sitl_dir(tmp_path, monkeypatch):
    with pytest.raises(Px4SitlMissing, match=r"sitl_dir=.*no such directory.*PX4_SITL_DIR.*px4-sitl kit"):
        Px4Sih(tmp_path / "nonexistent", log_dir=tmp_path / "logs")
    with pytest.raises(Px4SitlMissing, match=r"no px4 binary .*PX4_SITL_DIR"):
        Px4Sih(tmp_path, log_dir=tmp_path / "logs")  # a directory without a build
    monkeypatch.delenv("PX4_SITL_DIR", raising=False)
    with pytest.raises(Px4SitlMissing, match=r"PX4_SITL_DIR is not set.*build\.sh"):
        px4_sitl_dir()
    monkeypatch.setenv("PX4_SITL_DIR", str(tmp_path / "nonexistent"))
    with pytest.raises(Px4SitlMissing, match=r"PX4_SITL_DIR='.*nonexistent'"):
        Px4Sih(log_dir=tmp_path / "logs")
    assert not (tmp_path / "logs").exists()  # nothing started, nothing written


def _sitl_or_skip() -> Path:
    try:
        return px4_sitl_dir()
    except Px4SitlMissing as exc:
        pytest.skip(f"real PX4 SITL not available: {exc}")


@pytest.fixture(scope="module")
def px4(tmp_path_factory):
    sitl = _sitl_or_skip()
    sim = Px4Sih(sitl, params={"MIS_TAKEOFF_ALT": 2.0}, log_dir=tmp_path_factory.mktemp("px4"), ready_timeout_s=60.0)
    sim.start()
    try:
        yield sim
    finally:
        sim.stop()


@pytest.mark.px4
def test_px4_starts_and_reports_ready(px4):
    assert px4.ready_after_s is not None and px4.ready_after_s < 60.0
    assert px4.alive() and px4.group_alive()
    assert b"Ready for takeoff" in px4.console_log.read_bytes()
    with Px4ApiLink() as link:
        assert link.wait_for(lambda: bool(link.rec.heartbeats) and link.landed_state() is not None, 5.0)
        assert link.armed() is False
        assert link.mode() == "AUTO.LOITER"
        assert link.landed_state() == "ON_GROUND"
        assert link.param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.0)  # the start-up override (default 2.5)


def _cpu_times() -> np.ndarray:
    return np.array(Path("/proc/stat").read_text().splitlines()[0].split()[1:9], float)


@pytest.mark.px4
def test_truth_arrives_at_25_hz(px4):
    n0, c0 = len(px4.truth), _cpu_times()
    time.sleep(3.0)
    d = _cpu_times() - c0  # user nice system idle iowait irq softirq steal
    idle, steal = (d[3] + d[4]) / d.sum(), d[7] / d.sum()
    a = px4.truth_arrays()
    t = a["t_mono"][n0:]
    rate_hz = (len(t) - 1) / (t[-1] - t[0])
    # PX4 SITL runs its links late when it gets no CPU (a saturated machine, or the host stealing it):
    # 25 Hz is then out of reach and only a live stream is required
    starved = idle < 0.2 or steal > 0.05
    low = 5.0 if starved else 20.0
    assert low < rate_hz < 30.0, (f"truth rate {rate_hz:.1f} Hz, expected about 25 (CPU idle {idle:.0%}, steal "
                                  f"{steal:.0%} in the window)")
    assert np.all(np.isfinite(a["pos_enu_m"])) and np.all(np.isfinite(a["quat_wxyz"]))
    assert np.allclose(np.linalg.norm(a["quat_wxyz"], axis=1), 1.0, atol=1e-3)
    assert np.abs(a["pos_enu_m"][n0:]).max() < 0.05  # on the ground, where it started
    assert np.abs(a["vel_enu_mps"][n0:]).max() < 0.05


@pytest.mark.px4
@pytest.mark.slow
def test_offboard_takeoff_with_the_mavsdk_example_pattern_climbs_and_lands(px4):
    """arm; one setpoint at the current position; OFFBOARD at once (the setpoint repeated at 20 Hz, as
    MAVSDK's examples/offboard_position_ned.py does); climb 1.5 m; land; judged on SIH's truth."""
    with Px4ApiLink() as link:
        assert link.wait_for(lambda: link.local_position_ned() is not None and bool(link.rec.heartbeats), 5.0)
        end = time.monotonic() + 10.0  # a starved SITL can fail a preflight check for a while (sensor timeouts)
        while (ack := link.arm()).result != 0 and time.monotonic() < end:
            time.sleep(1.0)
        assert ack.result == 0, f"arm: COMMAND_ACK results {ack.results}; PX4 said {link.rec.statustext[-3:]}"
        n, e, d = link.local_position_ned()
        link.set_position_ned(n, e, d, 0.0)
        ack = link.set_mode("OFFBOARD")  # PX4 ACKs twice: the MAVLink receiver's, then commander's verdict
        assert ack.result == 0, f"OFFBOARD right after the first setpoint: COMMAND_ACK results {ack.results}"
        link.set_position_ned(n, e, d - CLIMB_M, 0.0)

        def truth_up() -> float:
            s = px4.truth.latest()
            return float(s["pos_enu_m"][2]) if s is not None else 0.0

        end = time.monotonic() + 15.0
        while truth_up() < 1.0 and time.monotonic() < end:
            time.sleep(0.1)
        assert truth_up() >= 1.0, f"truth height {truth_up():.2f} m 15 s after OFFBOARD, expected >= 1.0"
        assert link.wait_for(lambda: link.landed_state() == "IN_AIR" and link.mode() == "OFFBOARD", 3.0)
        time.sleep(2.0)
        peak_m = float(px4.truth_arrays()["pos_enu_m"][:, 2].max())
        ack = link.land()
        assert ack.result == 0, f"land: COMMAND_ACK results {ack.results}"
        link.stop_setpoints()
        assert link.wait_for(lambda: link.armed() is False, 30.0), "not disarmed 30 s after the land command"
        assert link.landed_state() == "ON_GROUND"
    final = px4.truth.latest()
    assert 1.0 <= peak_m < 3.0
    # SIH's ground is the start altitude; a loaded machine lets the vehicle sink into it by up to ~0.2 m
    assert abs(float(final["pos_enu_m"][2])) < 0.3
    assert np.linalg.norm(final["vel_enu_mps"]) < 0.05


@pytest.mark.px4
def test_driver_stops_px4_and_leaves_nothing_behind(px4):
    pid, root = px4.pid, px4._root
    px4.stop()
    assert px4.returncode is not None and not px4.alive() and not px4.group_alive()
    with pytest.raises(ProcessLookupError):
        import os

        os.kill(pid, 0)
    assert root is not None and not root.exists()  # the fresh rootfs is removed
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", API_LISTEN_PORT))  # PX4's port is free again
    assert (px4.log_dir / "truth.npz").stat().st_size > 0
    truth = np.load(px4.log_dir / "truth.npz")
    assert truth["pos_enu_m"].shape[1] == 3 and len(truth["t"]) > 100
    assert px4.ulogs and all(p.stat().st_size > 0 for p in px4.ulogs)
    px4.stop()  # idempotent

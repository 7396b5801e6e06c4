"""The estimator-error model (sim/estimator_error.py) and the mock PX4 reporting its estimate = truth + error."""

from __future__ import annotations

import math
import socket
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from flightstack.params import ParamError
from sim.autopilot import AutopilotConfig, AutopilotConfigError, MockAutopilot
from sim.estimator_error import PX4_SIH_FIT, EstimatorError, EstimatorErrorParams, fit_error_series, gauss_markov_fit


def _series(model: EstimatorError, dt_s: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    err, bias = np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        model.step(dt_s)
        err[k], bias[k] = model.error_ned_m(), model.bias_ned_m
    return err, bias


def test_model_statistics_match_its_parameters():
    p = EstimatorErrorParams(bias_h_std_m=0.1, bias_v_std_m=0.2, bias_tau_h_s=2.0, bias_tau_v_s=3.0,
                             noise_h_std_m=0.02, noise_v_std_m=0.03)
    dt = 0.05
    err, bias = _series(EstimatorError(p, seed=1), dt, 40_000)  # 2000 s: ~500 correlation times
    np.testing.assert_allclose(bias.std(axis=0), [0.1, 0.1, 0.2], rtol=0.12)
    for axis, tau in ((0, 2.0), (1, 2.0), (2, 3.0)):
        b = bias[:, axis] - bias[:, axis].mean()
        lag = int(round(tau / dt))
        rho = float(np.dot(b[:-lag], b[lag:]) / np.dot(b, b))
        assert rho == pytest.approx(math.exp(-1.0), abs=0.08), (axis, rho)
    noise = err - bias - EstimatorError(p, seed=1).offset_ned_m  # the same seed draws the same offset first
    np.testing.assert_allclose(noise.std(axis=0), [0.02, 0.02, 0.03], rtol=0.05)
    offsets = np.array([EstimatorError(p, seed=s).offset_ned_m for s in range(600)])
    np.testing.assert_allclose(offsets.std(axis=0), [p.offset_h_std_m, p.offset_h_std_m, p.offset_v_std_m],
                               rtol=0.12)
    # seeded: the same seed, the same series
    np.testing.assert_array_equal(_series(EstimatorError(p, seed=7), dt, 50)[0],
                                  _series(EstimatorError(p, seed=7), dt, 50)[0])


def test_fit_recovers_parameters_from_irregular_samples():
    p = EstimatorErrorParams(offset_h_std_m=0.0, offset_v_std_m=0.0, bias_h_std_m=0.15, bias_tau_h_s=2.0,
                             noise_h_std_m=0.0, noise_v_std_m=0.0)
    rng = np.random.default_rng(3)
    model = EstimatorError(p, seed=4)
    t, e, now = [], [], 0.0
    for _ in range(6000):  # ~240 s at ~25 Hz with jittered spacing, as the measured series
        dt = float(rng.uniform(0.03, 0.05))
        model.step(dt)
        now += dt
        t.append(now)
        e.append(model.error_ned_m()[0])
    std, tau, noise = gauss_markov_fit(np.asarray(t), np.asarray(e))
    assert std == pytest.approx(0.15, rel=0.2) and tau == pytest.approx(2.0, rel=0.3) and noise < 0.05


def test_fit_values_and_checks():
    # the defaults are the fit to the measured PX4 SIH series (08:50 UTC runs), within the fit's spread
    root = Path(__file__).resolve().parents[1] / "tools" / "results" / "px4_sitl"
    fit = fit_error_series(sorted(str(p) for p in root.glob("estimate_vs_truth_run*.npz")))
    assert fit["h"]["n_series"] >= 4
    assert fit["h"]["bias_std_m"] == pytest.approx(PX4_SIH_FIT.bias_h_std_m, rel=0.3)
    assert fit["h"]["tau_s"] == pytest.approx(PX4_SIH_FIT.bias_tau_h_s, rel=0.3)
    assert fit["v"]["bias_std_m"] == pytest.approx(PX4_SIH_FIT.bias_v_std_m, rel=0.3)
    assert fit["v"]["tau_s"] == pytest.approx(PX4_SIH_FIT.bias_tau_v_s, rel=0.3)
    with pytest.raises(ParamError, match="bias_tau_h_s"):
        EstimatorErrorParams(bias_tau_h_s=0.0)
    with pytest.raises(AutopilotConfigError, match="estimate_error"):
        AutopilotConfig(estimate_error="ekf3")
    assert AutopilotConfig().estimate_error == "none"


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _fly_stepped(model: str, seconds: float) -> tuple[MockAutopilot, list]:
    """The mock stepped on its own clock: armed in OFFBOARD at a 1.5 m hold setpoint; LOCAL_POSITION_NED and
    ODOMETRY received."""
    p_client, p_ap = _free_udp_port(), _free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p_client}")
    ap = MockAutopilot(AutopilotConfig(listen_port=p_ap, send_port=p_client, estimate_error=model, seed=5))
    ap.open()
    gcs = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)

    def feed(m):
        m._header = mavlink.MAVLink_header(m.id, srcSystem=245, srcComponent=190)
        ap._handle(m)

    sp = gcs.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b0000_1001_1111_1000,
                                                  0.0, 0.0, -1.5, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
    got = []
    try:
        feed(sp)
        feed(gcs.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
        feed(gcs.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        for k in range(int(seconds * 200)):
            if k % 10 == 0:
                feed(sp)
            ap._tick()
            if k % 20 == 0:
                while (m := rx.recv_match(type=["LOCAL_POSITION_NED", "ODOMETRY"], blocking=False)) is not None:
                    got.append(m)
        while (m := rx.recv_match(type=["LOCAL_POSITION_NED", "ODOMETRY"], blocking=True, timeout=0.2)) is not None:
            got.append(m)
    finally:
        ap.conn.close()
        rx.close()
    return ap, got


@pytest.mark.slow
@pytest.mark.parametrize("model", ["none", "px4"])
def test_mock_reports_truth_plus_model_error_and_keeps_truth(model):
    ap, got = _fly_stepped(model, 6.0)
    odo = [m for m in got if m.get_type() == "ODOMETRY"]
    got = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]
    # ODOMETRY's position variances as PX4 SIH reports them (its layout: 0, 6, 11) with the estimator error model;
    # the first entry NaN (unknown) for the exact truth
    assert odo
    cov = np.array([[m.pose_covariance[i] for i in (0, 6, 11)] for m in odo])
    if model == "none":
        assert np.all(np.isnan(cov[:, 0]))
    else:
        np.testing.assert_allclose(cov, 0.29 ** 2, rtol=1e-5)
    rec = ap.record()
    truth_ned = np.column_stack([rec["pos_enu"][:, 1], rec["pos_enu"][:, 0], -rec["pos_enu"][:, 2]])
    assert ap.mode.name == "OFFBOARD" and ap.armed and len(got) > 100
    # each report against the recorded truth of its step (time_boot_ms = the step's time)
    idx = np.searchsorted(rec["t"], [m.time_boot_ms * 1e-3 - 1e-6 for m in got])
    est = np.array([[m.x, m.y, m.z] for m in got])
    diff = est - truth_ned[idx]
    if model == "none":
        np.testing.assert_allclose(diff, 0.0, atol=1e-5)
        np.testing.assert_allclose(truth_ned[-1], [0.0, 0.0, -1.5], atol=0.1)
        assert ap.summary()["estimate_error"] == {"model": "none"}
        return
    e = ap.estimator
    # the reported error is the model's: offset + a bias within a few of its std + noise
    lo = e.offset_ned_m - 4 * np.array([PX4_SIH_FIT.bias_h_std_m, PX4_SIH_FIT.bias_h_std_m, PX4_SIH_FIT.bias_v_std_m])
    hi = 2 * e.offset_ned_m - lo
    assert np.all(diff.min(axis=0) >= lo - 0.02) and np.all(diff.max(axis=0) <= hi + 0.02)
    assert np.abs(diff - e.offset_ned_m).max() > 0.01  # it moves (bias + noise), not a constant shift
    assert np.abs(diff[-1] - e.error_ned_m()).max() < 0.1
    # PX4 flies to its estimate: the reported position holds the setpoint, the truth is off by the error
    np.testing.assert_allclose(est[-1], [0.0, 0.0, -1.5], atol=0.12)
    np.testing.assert_allclose(truth_ned[-1], np.array([0.0, 0.0, -1.5]) - e.slow_error_ned_m(), atol=0.12)
    s = ap.summary()["estimate_error"]
    assert s["model"] == "px4" and s["offset_ned_m"] == pytest.approx(list(e.offset_ned_m))

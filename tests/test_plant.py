"""sim.plant.RotorpyPlant: rotorpy Multirotor + SE3 tracking with PX4 trajectory-setpoint semantics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flightstack.planners.base import TrajectorySetpoint
from sim.plant import Plant, PlantError, RotorpyPlant, yaw_from_quat_wxyz


def test_protocol_and_initial_state():
    p = RotorpyPlant(seed=0)
    assert isinstance(p, Plant)
    s = p.reset([1.0, 2.0, 3.0], yaw_rad=0.5)
    assert s.t_s == 0.0
    np.testing.assert_allclose(s.pos_enu_m, [1, 2, 3])
    np.testing.assert_allclose(s.quat_wxyz, [math.cos(0.25), 0, 0, math.sin(0.25)])
    assert abs(s.yaw_rad - 0.5) < 1e-12
    # rotors start at hover speed sqrt(m g / (4 k_eta))
    k_eta, m = p.params["k_eta"], p.params["mass"]
    np.testing.assert_allclose(s.rotor_speeds_radps, math.sqrt(m * 9.81 / (4 * k_eta)))


def test_hover_holds_position_and_rates():
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 1.0], yaw_rad=0.3)
    s = p.step(2.0)
    assert s.t_s == pytest.approx(2.0)
    np.testing.assert_allclose(s.pos_enu_m, [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(s.vel_enu_mps, 0, atol=1e-6)
    np.testing.assert_allclose(s.acc_enu_mps2, 0, atol=1e-4)
    assert abs(s.yaw_rad - 0.3) < 1e-6


def test_position_step_converges_with_yaw():
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 1.0])
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(2.0, 1.0, 2.0), yaw_rad=1.0))
    s = p.step(6.0)
    np.testing.assert_allclose(s.pos_enu_m, [2, 1, 2], atol=0.06)
    assert np.linalg.norm(s.vel_enu_mps) < 0.05
    assert abs(s.yaw_rad - 1.0) < 0.02
    # the quaternion is body FLU -> world ENU: body x points along the heading in the world
    R = Rotation.from_quat(np.roll(s.quat_wxyz, -1)).as_matrix()
    np.testing.assert_allclose(R[:, 0], [math.cos(1.0), math.sin(1.0), 0.0], atol=0.02)


def test_moving_east_tilts_forward():
    """Accelerating east with heading east pitches the nose down: body x gets a negative world z."""
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 2.0], yaw_rad=0.0)
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(math.nan, math.nan, 2.0), vel_enu_mps=(2.0, 0.0, math.nan),
                                      yaw_rad=0.0))
    s = p.step(0.3)
    R = Rotation.from_quat(np.roll(s.quat_wxyz, -1)).as_matrix()
    assert R[2, 0] < -0.05  # nose down
    assert s.vel_enu_mps[0] > 0.2 and s.acc_enu_mps2[0] > 1.0


def test_velocity_tracking_with_altitude_hold():
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 2.0])
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(math.nan, math.nan, 2.0), vel_enu_mps=(1.0, -0.5, math.nan)))
    s = p.step(4.0)
    np.testing.assert_allclose(s.vel_enu_mps[:2], [1.0, -0.5], atol=0.06)
    assert abs(s.pos_enu_m[2] - 2.0) < 0.03
    assert s.pos_enu_m[0] > 3.0 and s.pos_enu_m[1] < -1.5


def test_yaw_rate_only():
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 1.0], yaw_rad=0.0)
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(0.0, 0.0, 1.0), yaw_rate_radps=0.5))
    s = p.step(2.0)
    assert abs(s.yaw_rad - 1.0) < 0.1
    assert abs(s.omega_flu_radps[2] - 0.5) < 0.05


def test_attitude_mode_hover_thrust_and_tilt():
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 5.0])
    p.set_attitude_setpoint([1.0, 0.0, 0.0, 0.0], 9.81)
    s = p.step(1.0)
    assert abs(s.vel_enu_mps[2]) < 0.05 and abs(s.pos_enu_m[2] - 5.0) < 0.05
    # roll right (positive roll about body x, FLU) tilts thrust towards -y (south) in ENU
    roll = 0.2
    p.set_attitude_setpoint([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0], 9.81 / math.cos(roll))
    s = p.step(1.0)
    assert s.vel_enu_mps[1] < -0.5
    assert abs(s.vel_enu_mps[2]) < 0.2


def test_ground_contact_and_disarm():
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 0.5])
    p.set_armed(False)
    zs = []
    for _ in range(40):
        zs.append(p.step(0.05).pos_enu_m[2])
    assert min(zs) >= 0.0
    s = p.state
    assert s.on_ground and s.pos_enu_m[2] == 0.0 and abs(s.vel_enu_mps[2]) < 1e-9
    # commanding a position below ground while armed never goes through the floor
    p.set_armed(True)
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(0.0, 0.0, -1.0)))
    assert min(p.step(0.05).pos_enu_m[2] for _ in range(20)) >= 0.0
    # take off again from the ground
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(0.0, 0.0, 1.0)))
    s = p.step(4.0)
    assert abs(s.pos_enu_m[2] - 1.0) < 0.05


@pytest.mark.parametrize(("max_step_s", "tol_m"), [(0.0025, 2e-3), (0.0005, 2e-5)])
def test_matches_rotorpy_adaptive_integrator(max_step_s, tol_m):
    """Our fixed-step RK4 agrees with rotorpy's own Multirotor.step (scipy RK45, tight tolerances) when
    both get the same motor-command sequence (the one our closed loop produced in a manoeuvre that
    saturates the motors); the error shrinks with the integration step (4th order)."""
    from rotorpy.vehicles.multirotor import Multirotor

    p = RotorpyPlant(seed=0, rate_hz=200, max_integration_step_s=max_step_s)
    p.reset([0.0, 0.0, 1.0])
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(1.0, -0.5, 1.5), yaw_rad=0.4))
    ref = Multirotor(p.params, control_abstraction="cmd_motor_speeds", aero=True, enable_ground=True,
                     integrator_kwargs={"method": "RK45", "rtol": 1e-10, "atol": 1e-12})
    ref_state = {k: np.array(v, dtype=float) for k, v in p._s.items()}
    for _ in range(100):
        p.step(p.dt_s)
        ref_state = ref.step(ref_state, {"cmd_motor_speeds": p._cmd.copy()}, p.dt_s)
    assert np.linalg.norm(p._s["x"] - [0.0, 0.0, 1.0]) > 0.05  # it did move
    np.testing.assert_allclose(p._s["x"], ref_state["x"], atol=tol_m)
    np.testing.assert_allclose(p._s["v"], ref_state["v"], atol=5 * tol_m)
    np.testing.assert_allclose(p._s["q"], ref_state["q"], atol=5 * tol_m)


def test_deterministic_by_seed_with_gusts():
    def run(seed):
        p = RotorpyPlant(seed=seed, wind=(1.0, 0.0, 0.0), gust_std_mps=1.0, record=True)
        p.reset([0.0, 0.0, 1.0])
        p.set_setpoint(TrajectorySetpoint(pos_enu_m=(1.0, 1.0, 1.5), yaw_rad=0.0))
        p.step(1.5)
        return p.history()

    a, b, c = run(3), run(3), run(4)
    assert a["t"].shape == (301,) and a["pos_enu"].shape == (301, 3) and a["quat_wxyz"].shape == (301, 4)
    np.testing.assert_array_equal(a["pos_enu"], b["pos_enu"])
    np.testing.assert_array_equal(a["quat_wxyz"], b["quat_wxyz"])
    assert np.abs(a["pos_enu"] - c["pos_enu"]).max() > 1e-4
    np.testing.assert_allclose(np.linalg.norm(a["quat_wxyz"], axis=1), 1.0, atol=1e-9)


def test_constant_wind_is_rejected_by_integral_action():
    p = RotorpyPlant(seed=0, wind=(3.0, 0.0, 0.0))
    p.reset([0.0, 0.0, 2.0])
    x = [p.step(1.0).pos_enu_m[0] for _ in range(12)]
    assert max(x) > 0.1  # pushed downwind (3 m/s wind, no feed-forward)
    assert x[-1] < 0.5 * max(x)  # the integrator pulls it back (PX4-like slow I gain)
    assert abs(p.state.pos_enu_m[2] - 2.0) < 0.02


def test_yaw_helper_and_frames():
    for yaw in (-3.0, -1.0, 0.0, 0.7, 3.1):
        q = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        assert abs(math.remainder(yaw_from_quat_wxyz(q) - yaw, 2 * math.pi)) < 1e-12


@pytest.mark.parametrize(
    "call",
    [
        lambda p: p.reset([0.0, math.nan, 1.0]),
        lambda p: p.reset([0.0, 1.0]),
        lambda p: p.step(-0.1),
        lambda p: p.set_setpoint(TrajectorySetpoint(pos_enu_m=(math.inf, 0.0, 1.0))),
        lambda p: p.set_attitude_setpoint([0.0, 0.0, 0.0, 0.0], 9.81),
        lambda p: p.set_attitude_setpoint([1.0, 0.0, 0.0, 0.0], -1.0),
    ],
)
def test_bad_input_raises_plant_error(call):
    p = RotorpyPlant(seed=0)
    with pytest.raises(PlantError):
        call(p)


def test_bad_constructor_args():
    with pytest.raises(PlantError, match="rate_hz"):
        RotorpyPlant(rate_hz=0)
    with pytest.raises(PlantError, match="wind"):
        RotorpyPlant(wind=(1.0, 2.0))


def test_lean_model_equals_rotorpy_functions():
    """The lean re-implementation gives rotorpy's own s_dot, SE3 and cmd_ctatt outputs at random states."""
    from sim.plant_dynamics import LeanModel

    p = RotorpyPlant(seed=0, dynamics="rotorpy")
    veh, ctl = p._vehicle, p._controller
    lean = LeanModel(veh, ctl)
    rng = np.random.default_rng(7)
    for i in range(40):
        q = rng.normal(size=4)
        q *= (1.0 + 0.01 * rng.normal()) / np.linalg.norm(q)  # slightly non-unit, as inside RK4 stages
        z = 0.0 if i % 5 == 0 else rng.uniform(0.5, 5.0)  # some states on the ground
        s = np.concatenate([[rng.uniform(-5, 5), rng.uniform(-5, 5), z], rng.normal(scale=3.0, size=3), q,
                            rng.normal(scale=2.0, size=3), rng.normal(scale=2.0, size=3),
                            rng.uniform(200.0, 900.0, size=4)])
        cmd = rng.uniform(0.0, 1500.0, size=4)
        np.testing.assert_allclose(lean.s_dot(s, cmd), veh._s_dot_fn(0.0, s, cmd), rtol=1e-10, atol=1e-9)
        st = {"x": s[0:3], "v": s[3:6], "q": s[6:10] / np.linalg.norm(s[6:10]), "w": s[10:13]}
        sn = s.copy()
        sn[6:10] = st["q"]
        flat = {"x": rng.normal(size=3), "x_dot": rng.normal(size=3), "x_ddot": rng.normal(size=3),
                "x_dddot": np.zeros(3), "x_ddddot": np.zeros(3), "yaw": rng.uniform(-3, 3),
                "yaw_dot": rng.normal()}
        ref = ctl.update(0.0, st, flat)["cmd_motor_speeds"]
        got = lean.se3(sn, flat["x"], flat["x_dot"], flat["x_ddot"], flat["yaw"], flat["yaw_dot"])
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-7)
        q_des = rng.normal(size=4)
        q_des /= np.linalg.norm(q_des)
        veh.control_abstraction = "cmd_ctatt"
        try:
            ref = veh.get_cmd_motor_speeds(st, {"cmd_thrust": 6.0, "cmd_q": q_des})
        finally:
            veh.control_abstraction = "cmd_motor_speeds"
        np.testing.assert_allclose(lean.ctatt(sn, q_des, 6.0), ref, rtol=1e-9, atol=1e-7)


def test_lean_and_rotorpy_paths_fly_the_same():
    states = []
    for dyn in ("lean", "rotorpy"):
        p = RotorpyPlant(seed=0, dynamics=dyn, wind=(1.0, -0.5, 0.0))
        p.reset([0.0, 0.0, 1.0])
        p.set_setpoint(TrajectorySetpoint(pos_enu_m=(1.0, 1.0, 2.0), yaw_rad=0.7))
        states.append(p.step(0.5))
    np.testing.assert_allclose(states[0].pos_enu_m, states[1].pos_enu_m, atol=1e-9)
    np.testing.assert_allclose(states[0].quat_wxyz, states[1].quat_wxyz, atol=1e-9)
    with pytest.raises(PlantError, match="dynamics"):
        RotorpyPlant(dynamics="fast")


def test_prioritized_mixer_keeps_thrust_and_roll_pitch_and_sacrifices_yaw():
    """The allocation of an autopilot (PX4 sequential desaturation / ArduCopter mixer): unsaturated demands are
    rotorpy's ``TM_to_f @ TM`` exactly; a saturating yaw demand keeps the collective thrust and the roll/pitch
    moments and gets only the yaw that fits; every rotor thrust stays in range."""
    from sim.plant import prioritized_rotor_thrusts

    p = RotorpyPlant(seed=0)
    M = np.array(p._controller.TM_to_f, dtype=float)
    k = float(p.params["k_eta"])
    f_min, f_max = k * float(p.params["rotor_speed_min"]) ** 2, k * float(p.params["rotor_speed_max"]) ** 2
    hover = p.mass_kg * 9.81
    small = np.array([hover, 1e-3, -2e-3, 1e-4])
    np.testing.assert_allclose(prioritized_rotor_thrusts(M, small, f_min, f_max), M @ small, rtol=1e-12)
    TM_inv = np.linalg.inv(M)
    big_yaw = np.array([hover, 2e-3, 0.0, 0.5])  # far more yaw than the rotors can give at this thrust
    f = prioritized_rotor_thrusts(M, big_yaw, f_min, f_max)
    assert np.all(f >= f_min - 1e-9) and np.all(f <= f_max + 1e-9)
    got = TM_inv @ f
    assert got[0] == pytest.approx(hover, rel=1e-9)  # collective kept
    np.testing.assert_allclose(got[1:3], big_yaw[1:3], atol=1e-9)  # roll/pitch kept
    assert 0.0 < got[3] < big_yaw[3]  # yaw reduced to what fits
    plain = np.clip(M @ big_yaw, f_min, f_max)  # rotorpy: clipping turns it into a thrust surge
    assert (TM_inv @ plain)[0] > 1.5 * hover


@pytest.mark.parametrize("mixer", ["prioritized", "rotorpy"])
def test_yaw_step_at_hover_does_not_launch_the_vehicle(mixer):
    """A yaw setpoint step (11 deg) with a yaw-rate feed-forward at hover (what a new plan can send): with the
    prioritized mixer the vehicle holds its altitude within 3 cm; rotorpy's clipping mixer climbs 15 cm in 0.3 s
    (the failure mode it replaces)."""
    p = RotorpyPlant(seed=0, mixer=mixer)
    p.reset([0.0, 0.0, 1.0], yaw_rad=0.2)
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(0.0, 0.0, 1.0), vel_enu_mps=(0.0, 0.0, 0.0),
                                      acc_enu_mps2=(0.0, 0.0, 0.0), yaw_rad=0.2))
    p.step(0.5)
    p.set_setpoint(TrajectorySetpoint(pos_enu_m=(0.0, 0.0, 1.0), vel_enu_mps=(0.0, 0.0, 0.0),
                                      acc_enu_mps2=(0.0, 0.0, 0.0), yaw_rad=0.0, yaw_rate_radps=-1.0))
    z = [p.step(0.005).pos_enu_m[2] for _ in range(60)]
    if mixer == "prioritized":
        assert max(abs(v - 1.0) for v in z) < 0.03
    else:
        assert max(z) > 1.1
    with pytest.raises(PlantError, match="mixer"):
        RotorpyPlant(mixer="fancy")


def _tilt_deg(quat_wxyz: np.ndarray) -> float:
    R = Rotation.from_quat(np.roll(quat_wxyz, -1)).as_matrix()
    return math.degrees(math.acos(float(np.clip(R[2, 2], -1.0, 1.0))))


def test_tilt_limit_caps_a_large_horizontal_demand_and_keeps_altitude():
    """PX4's MPC_TILTMAX_AIR (45 deg by default): a 20 m/s^2 eastward acceleration feed-forward would tilt the
    SE3 controller's thrust 64 deg; with the limit the vehicle stays within the limit (plus the attitude loop's
    overshoot), holds its altitude and accelerates at about g tan(45 deg); without it, it tilts past 60 deg."""
    sp = TrajectorySetpoint(pos_enu_m=(math.nan, math.nan, 2.0), vel_enu_mps=(math.nan, math.nan, 0.0),
                            acc_enu_mps2=(20.0, 0.0, 0.0), yaw_rad=0.0)
    runs = {}
    for name, tilt in (("limited", math.radians(45.0)), ("unlimited", None)):
        p = RotorpyPlant(seed=0, aero=False, max_tilt_rad=tilt)
        p.reset([0.0, 0.0, 2.0])
        p.set_setpoint(sp)
        states = [p.step(0.005) for _ in range(100)]
        runs[name] = (p, states)
    p, states = runs["limited"]
    assert p.max_tilt_rad == pytest.approx(math.radians(45.0))
    assert p.tilt_limited
    assert max(_tilt_deg(s.quat_wxyz) for s in states) < 47.0
    assert max(abs(s.pos_enu_m[2] - 2.0) for s in states) < 0.05
    late = [s.acc_enu_mps2[0] for s in states[60:]]
    assert np.mean(late) == pytest.approx(9.81, rel=0.08)
    _, free = runs["unlimited"]
    assert max(_tilt_deg(s.quat_wxyz) for s in free) > 60.0


def test_tilt_limit_changes_nothing_below_the_limit():
    """A gentle position step never reaches 45 deg: the limited and the unlimited plant fly identically."""
    out = []
    for tilt in (math.radians(45.0), None):
        p = RotorpyPlant(seed=0, max_tilt_rad=tilt, wind=(0.5, 0.0, 0.0))
        p.reset([0.0, 0.0, 1.0])
        p.set_setpoint(TrajectorySetpoint(pos_enu_m=(0.5, 0.3, 1.2), yaw_rad=0.3))
        states = [p.step(0.01) for _ in range(100)]
        assert max(_tilt_deg(s.quat_wxyz) for s in states) < 30.0
        assert not p.tilt_limited
        out.append(states[-1])
    np.testing.assert_array_equal(out[0].pos_enu_m, out[1].pos_enu_m)
    np.testing.assert_array_equal(out[0].quat_wxyz, out[1].quat_wxyz)


def test_tilt_limit_keeps_the_thrust_up_under_a_dive_demand():
    """A demand to accelerate down faster than gravity points the SE3 force downwards; the limited controller
    holds a small upward thrust (0.1 g) within the tilt limit instead, so the vehicle stays upright while it
    drops."""
    sp = TrajectorySetpoint(pos_enu_m=(math.nan, math.nan, math.nan), vel_enu_mps=(math.nan, math.nan, math.nan),
                            acc_enu_mps2=(3.0, 0.0, -15.0), yaw_rad=0.0)
    p = RotorpyPlant(seed=0, aero=False)
    p.reset([0.0, 0.0, 20.0])
    p.set_setpoint(sp)
    states = [p.step(0.005) for _ in range(60)]
    assert max(_tilt_deg(s.quat_wxyz) for s in states) < 47.0
    assert states[-1].vel_enu_mps[2] < -2.0  # it does drop
    assert p.tilt_limited


@pytest.mark.parametrize("tilt", [0.0, -0.1, math.pi / 2, math.nan])
def test_tilt_limit_rejects_bad_values(tilt):
    with pytest.raises(PlantError, match="max_tilt_rad"):
        RotorpyPlant(max_tilt_rad=tilt)


def test_tilt_limit_lets_a_climbing_vehicle_descend_under_noisy_horizontal_demands():
    """Regression (SITL paper seeds 1, 4, 7 climbed to 40-50 m): a vehicle climbing at 3 m/s told to slow its
    climb (velocity setpoint 1 m/s below its own, 7.8 m/s^2 down) with a horizontal demand of 2 m/s^2 whose sign
    flips every 0.1 s. Tilting against the small vertical demand swung the attitude to the limit and back, the
    allocator raised the collective to make those moments, and the vehicle hovered 1.5 m up instead of
    descending. Built against g / 2, the attitude stays near 20 deg and the vehicle descends."""
    rng = np.random.default_rng(0)
    p = RotorpyPlant(seed=0)
    p.reset([0.0, 0.0, 3.0])
    p._s["v"] = np.array([0.0, 0.0, 3.0])
    zs, tilts = [], []
    for _ in range(20):
        st = p.state
        v = st.vel_enu_mps.copy()
        v[2] -= 1.0
        a = (float(rng.choice([-2.0, 2.0])), float(rng.choice([-2.0, 2.0])), -7.8)
        p.set_setpoint(TrajectorySetpoint(pos_enu_m=tuple(st.pos_enu_m + 0.1 * v), vel_enu_mps=tuple(v),
                                          acc_enu_mps2=a, yaw_rad=st.yaw_rad, yaw_rate_radps=0.0))
        for _ in range(20):
            st = p.step(0.005)
            tilts.append(_tilt_deg(st.quat_wxyz))
        zs.append(st.pos_enu_m[2])
    assert max(zs) < 4.3  # the climb stops within about 0.5 s
    assert zs[14] < 3.0 and zs[-1] < zs[10] - 0.5  # and it descends
    assert max(tilts) < 47.0


def test_plant_attitude_helpers_agree_with_flightstack_rotations():
    """The plant's scalar fast paths (kept for speed in its inner loop) compute what flightstack.rotations does."""
    from flightstack.rotations import quat_to_rotation_matrix, yaw_from_quat
    from sim.plant_dynamics import _quat_xyzw_to_R

    rng = np.random.default_rng(7)
    for _ in range(200):
        q = rng.normal(size=4)
        R = _quat_xyzw_to_R(np.array([q[1], q[2], q[3], q[0]]))
        np.testing.assert_allclose(R, quat_to_rotation_matrix(q), atol=1e-12)
        q /= np.linalg.norm(q)
        assert abs(yaw_from_quat_wxyz(q) - yaw_from_quat(q)) < 1e-12

"""sim.lockstep + sim.flight_io: closed-loop timing semantics, collision truth, outcome, save/load/recheck.

The test planners here are honest Planner implementations used as test support: ``FollowPlanner`` plans exactly
along the reference (no obstacle avoidance), ``HoldPlanner`` plans hovering at a position that encodes the call
index (so the setpoint in force reveals which plan the vehicle follows), optionally sleeping to cost real compute
time. The closed-loop flights with the real planner are at the bottom (marked slow).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from flightstack.collision import min_scale
from flightstack.geometry import Polytope
from flightstack.planners.base import Plan, PlanStatus
from sim.flight_io import FlightFileError, load_flight, load_trajectory, load_world, recheck
from sim.lockstep import FlightResult, LockstepError, fly, quat_wxyz_to_rotation, rpy_from_quat_wxyz
from sim.plant import RotorpyPlant
from sim.world import make_scenario

G = 9.80665
HOVER_U = np.array([0.0, 0.0, 0.0, G])


class FollowPlanner:
    """Plans exactly along the reference from the state's time (hover inputs); ignores obstacles."""

    name = "follow"
    dt_s = 0.1
    horizon = 16

    def __init__(self) -> None:
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def plan(self, state, reference, obstacles) -> Plan:
        S = reference.window(state.t_s, self.dt_s, self.horizon + 1)
        return Plan(state.t_s, self.dt_s, S, np.tile(HOVER_U, (self.horizon, 1)), PlanStatus.CONVERGED)


class HoldPlanner:
    """Plan i (counted from the last reset) hovers at ``base + (0, step_m * (i + 1), 0)``; sleeps ``sleep_s``."""

    name = "hold"
    dt_s = 0.1
    horizon = 5

    def __init__(self, base, sleep_s: float = 0.0, step_m: float = 0.01) -> None:
        self.base = np.asarray(base, float)
        self.sleep_s = sleep_s
        self.step_m = step_m
        self.calls: list = []

    def reset(self) -> None:
        self.calls = []

    def target(self, i: int) -> np.ndarray:
        return self.base + np.array([0.0, self.step_m * (i + 1), 0.0])

    def plan(self, state, reference, obstacles) -> Plan:
        if self.sleep_s:
            time.sleep(self.sleep_s)
        i = len(self.calls)
        self.calls.append(state)
        S = np.zeros((self.horizon + 1, 9))
        S[:, :3] = self.target(i)
        return Plan(state.t_s, self.dt_s, S, np.tile(HOVER_U, (self.horizon, 1)), PlanStatus.CONVERGED)


class FaultyPlanner(FollowPlanner):
    """Call k: k % 4 == 1 raises, == 2 returns NaN states, == 3 returns FAILED, else a good plan."""

    name = "faulty"

    def __init__(self) -> None:
        super().__init__()
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def plan(self, state, reference, obstacles) -> Plan:
        k, self.k = self.k, self.k + 1
        p = super().plan(state, reference, obstacles)
        if k % 4 == 1:
            raise RuntimeError("solver exploded")
        if k % 4 == 2:
            p.states[3, 1] = math.nan
        if k % 4 == 3:
            p.status = PlanStatus.FAILED
        return p


# ----------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def wall_flight() -> FlightResult:
    return fly(make_scenario("wall", 0), FollowPlanner(), compute_scale=0.0)


@pytest.fixture(scope="module")
def gap_flight() -> FlightResult:
    return fly(make_scenario("gap", 0), FollowPlanner(), compute_scale=1.0)


def _steps(t_s: float, rate_hz: float = 200.0) -> int:
    return int(round(t_s * rate_hz))


def _check_timing(res: FlightResult, planner: HoldPlanner, start: np.ndarray, compute_scale: float) -> None:
    """Every timing rule of the module docstring, checked exactly against the records."""
    spp = 20
    recs = res.plans
    assert len(recs) == len(planner.calls) >= 3
    for i, r in enumerate(recs):
        n = _steps(r.t_start_s)
        assert n % spp == 0 and abs(r.t_start_s - n / 200.0) < 1e-12  # starts on a tick
        assert r.latency_s == r.solve_time_s * compute_scale  # compute_scale honoured
        assert r.solve_time_s >= planner.sleep_s
        apply = n + math.ceil(r.latency_s * 200.0 - 1e-9)
        assert _steps(r.t_apply_s) == apply
        assert r.overrun == (r.latency_s > 0.1)
        # the planner saw the true state at its tick
        st = planner.calls[i]
        assert st.t_s == r.t_start_s
        np.testing.assert_array_equal(st.pos_enu_m, res.pos_enu_m[n])
        if i + 1 < len(recs):
            nxt = max(math.ceil(apply / spp) * spp, n + spp)  # an overrun delays the next plan to the next tick
            assert _steps(recs[i + 1].t_start_s) == nxt
            assert r.ticks_skipped == nxt // spp - n // spp - 1
    assert res.deadline_overruns == sum(r.overrun for r in recs)
    assert res.skipped_ticks == sum(r.ticks_skipped for r in recs)
    # the plan in force at every plant sample: the last one applied by then; before that the start is held
    applies = np.array([_steps(r.t_apply_s) for r in recs])
    for k in range(len(res.t_s)):
        live = np.flatnonzero(applies <= k)
        expect = int(live[-1]) if live.size else -1
        assert res.plan_index[k] == expect, k
        want = start if expect < 0 else planner.target(expect)
        np.testing.assert_allclose(res.setpoint_pos_enu_m[k], want, atol=1e-12)


def test_state_conversion_matches_the_prediction_model():
    """The planner's roll/pitch/yaw from the plant quaternion give the model's rotation back."""
    import torch
    from scipy.spatial.transform import Rotation

    from flightstack.models import QuadrotorModel

    model = QuadrotorModel(dt_s=0.1)
    xyzw = Rotation.random(20, random_state=3).as_quat()
    wxyz = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    for q in wxyz:
        s = np.zeros(9)
        s[6:] = rpy_from_quat_wxyz(q)
        R_model = model.rotation(torch.as_tensor(s)).numpy()
        np.testing.assert_allclose(R_model, quat_wxyz_to_rotation(q), atol=1e-12)


# ----------------------------------------------------------------------------------------------- timing
def test_latency_scaled_overrun_delays_next_plan():
    sc = make_scenario("wall", 0)
    planner = HoldPlanner(sc.start_enu_m, sleep_s=0.012)
    res = fly(sc, planner, compute_scale=10.0, max_time_s=1.5)
    _check_timing(res, planner, sc.start_enu_m, 10.0)
    # >= 0.12 s latency each: every plan overran and pushed the next one at least one tick
    assert res.deadline_overruns == len(res.plans)
    assert all(r.ticks_skipped >= 1 for r in res.plans[:-1])
    assert all(r.latency_s >= 0.12 for r in res.plans)
    assert res.plans[0].t_apply_s >= 0.12  # the start was held that long
    assert res.plan_index[_steps(0.1)] == -1


def test_zero_latency_applies_at_the_tick():
    sc = make_scenario("wall", 0)
    planner = HoldPlanner(sc.start_enu_m)
    res = fly(sc, planner, compute_scale=0.0, max_time_s=1.0)
    _check_timing(res, planner, sc.start_enu_m, 0.0)
    assert [r.t_start_s for r in res.plans] == pytest.approx(0.1 * np.arange(11))
    assert all(r.t_apply_s == r.t_start_s for r in res.plans)
    assert res.deadline_overruns == 0 and res.skipped_ticks == 0
    assert res.outcome == "timeout" and res.flight_time_s == pytest.approx(1.0)


def test_unscaled_latency_and_period_validation():
    sc = make_scenario("wall", 0)
    planner = HoldPlanner(sc.start_enu_m, sleep_s=0.03)
    res = fly(sc, planner, compute_scale=1.0, max_time_s=0.6, planner_period_s=0.05)
    # 0.03 s sleep: each plan takes effect 6+ plant steps after its tick, the next one starts 2 ticks on
    for r in res.plans:
        assert r.t_apply_s - r.t_start_s >= 0.03 - 1e-12
        assert r.t_apply_s - r.t_start_s == pytest.approx(math.ceil(r.latency_s * 200 - 1e-9) / 200)
    assert res.planner_period_s == 0.05
    with pytest.raises(LockstepError, match="planner_period_s.*multiple"):
        fly(sc, planner, planner_period_s=0.0123)
    with pytest.raises(LockstepError, match="compute_scale"):
        fly(sc, planner, compute_scale=-1.0)
    with pytest.raises(LockstepError, match="max_time_s"):
        fly(sc, planner, max_time_s=0.0)
    with pytest.raises(LockstepError, match="planner: expected an object with plan"):
        fly(sc, object())
    with pytest.raises(LockstepError, match="scenario"):
        fly("wall", planner)
    with pytest.raises(LockstepError, match="cost_weights"):
        fly(sc, planner, max_time_s=0.1, cost_weights={"Q_s": [1.0] * 3, "Q_u": [1.0] * 4})


def test_faulty_plans_never_reach_the_vehicle():
    sc = make_scenario("wall", 0)
    res = fly(sc, FaultyPlanner(), compute_scale=0.0, max_time_s=1.5)
    assert res.outcome == "timeout"  # the flight went on
    statuses = [r.status for r in res.plans]
    assert statuses[:4] == ["CONVERGED", "ERROR", "REJECTED", "FAILED"]
    assert res.planner_errors == statuses.count("ERROR") >= 3
    assert res.rejected_plans == statuses.count("REJECTED") >= 3
    assert res.status_counts["FAILED"] >= 3
    assert "solver exploded" in res.plans[1].message and "non-finite" in res.plans[2].message
    used = set(res.plan_index.tolist()) - {-1}
    assert used == {r.index for r in res.plans if r.applied}
    assert all(res.plans[i].status == "CONVERGED" for i in used)
    # while bad plans come in, the previous good plan stays in force
    k = _steps(0.25)
    assert res.plan_index[k] == 0


# ----------------------------------------------------------------------------------------------- collisions
def test_collision_with_wall_detected_exactly(wall_flight):
    res = wall_flight
    assert res.outcome == "collision" and not res.success and not res.reached_goal
    ev = res.collision
    assert ev.obstacle_name == "wall" and ev.part_name.startswith("rotor_front")
    assert ev.alpha < 1.0
    # the flight stopped at the collision sample
    assert res.flight_time_s == ev.t_s and len(res.t_s) == ev.step + 1
    # geometry: the wall's face is at y = 4.85; the front rotor guards reach about 0.20 m ahead
    assert 4.55 < res.pos_enu_m[ev.step, 1] < 4.70
    # exact re-check with min_scale: alpha < 1 at the event, every part clear one sample earlier
    wall = res.obstacles[0]
    R = quat_wxyz_to_rotation(res.quat_wxyz)
    a = min_scale(res.robot_parts[ev.part], R[ev.step], res.pos_enu_m[ev.step], wall)
    assert a == pytest.approx(ev.alpha, abs=1e-7)
    before = [min_scale(q, R[ev.step - 1], res.pos_enu_m[ev.step - 1], wall) for q in res.robot_parts]
    assert min(before) >= 1.0


def test_collision_on_a_tick_sample_stops_before_planning():
    """A wall placed so that contact starts exactly at a planner tick (sample 780 = 3.9 s)."""
    base = make_scenario("wall", 0)
    far = Polytope.box((1.5, 0.15, 1.0), (-0.6, 50.0, 1.0), name="far")
    free = dataclasses.replace(base, obstacles=[far])
    r0 = fly(free, FollowPlanner(), compute_scale=0.0, max_time_s=4.0)
    k = 780
    R = quat_wxyz_to_rotation(r0.quat_wxyz)
    parts = r0.robot_parts

    def front(j: int) -> float:
        return max(float(np.max(q.vertices() @ R[j].T, axis=0)[1]) for q in parts) + r0.pos_enu_m[j, 1]

    y_face = 0.5 * (front(k - 1) + front(k))
    wall = Polytope.box((1.5, 0.15, 1.0), (-0.6, y_face + 0.15, 1.0), name="wall")

    def alpha(j: int) -> float:
        return min(min_scale(q, R[j], r0.pos_enu_m[j], wall) for q in parts)

    assert alpha(k - 1) >= 1.0 > alpha(k)
    assert all(alpha(j) >= 1.0 for j in range(0, k - 1, 50))
    res = fly(dataclasses.replace(base, obstacles=[wall]), FollowPlanner(), compute_scale=0.0, max_time_s=4.0)
    np.testing.assert_array_equal(res.pos_enu_m, r0.pos_enu_m[: k + 1])  # same flight up to the contact
    assert res.collision.step == k and res.collision.t_s == pytest.approx(3.9)
    assert len(res.t_s) == len(res.setpoint_pos_enu_m) == len(res.plan_index) == len(res.vel_enu_mps) == k + 1
    assert max(r.t_start_s for r in res.plans) < res.collision.t_s  # no plan computed at or after the contact


def test_keep_flying_after_collision():
    res = fly(make_scenario("wall", 0), FollowPlanner(), compute_scale=0.0, max_time_s=5.0, stop_on_collision=False)
    assert res.outcome == "collision" and res.collision is not None
    assert res.flight_time_s == pytest.approx(5.0)
    assert res.collision_samples > 10  # it flew through the wall (no contact physics in the plant)
    assert res.pos_enu_m[-1, 1] > 5.5


# ----------------------------------------------------------------------------------------------- outcome, cost
def test_success_through_gap_and_cost(gap_flight):
    res = gap_flight
    sc = make_scenario("gap", 0)
    assert res.outcome == "success" and res.success and res.collision is None
    assert res.reached_goal and res.nav_time_s == res.flight_time_s
    assert res.nav_time_s < sc.time_limit_s
    assert res.final_goal_distance_m <= 0.5
    assert np.linalg.norm(res.pos_enu_m[-2] - sc.goal_enu_m) > 0.5  # stopped at the first sample in tolerance
    assert res.status_counts == {"CONVERGED": len(res.plans)}
    assert res.cost_weights_source == "default"
    # independent recomputation of the navigation cost at the 0.1 s control steps
    Qs = np.array(res.cost_weights["Q_s"])
    total = 0.0
    for k in range(0, len(res.t_s), 20):
        s = np.r_[res.pos_enu_m[k], res.vel_enu_mps[k], rpy_from_quat_wxyz(res.quat_wxyz[k])]
        e = s - sc.reference.window(res.t_s[k], 0.1, 1)[0]
        total += float(e @ (Qs * e))
    assert res.cost_state == pytest.approx(total, rel=1e-12)
    assert res.cost_input == 0.0  # the follow planner schedules hover inputs
    assert res.cost == res.cost_state
    # it tracked the reference through the slot: the slot is only 0.30 m high
    k = int(np.argmin(np.abs(res.pos_enu_m[:, 1] - 4.0)))
    assert abs(res.pos_enu_m[k, 2] - 1.0) < 0.1


def test_cost_weights_from_planner_and_argument():
    sc = make_scenario("wall", 0)
    planner = HoldPlanner(sc.start_enu_m)
    planner.Q_s = np.ones(9)
    planner.Q_u = np.ones(4)
    res = fly(sc, planner, compute_scale=0.0, max_time_s=0.3)
    assert res.cost_weights_source == "planner" and res.cost_weights["Q_s"] == [1.0] * 9
    res2 = fly(sc, planner, compute_scale=0.0, max_time_s=0.3,
               cost_weights={"Q_s": np.diag(np.full(9, 2.0)), "Q_u": [0, 0, 0, 1]})
    assert res2.cost_weights_source == "argument" and res2.cost_weights["Q_s"] == [2.0] * 9
    # identical flights (zero latency, deterministic plant): the state cost doubles with the weights
    assert res2.cost_state == pytest.approx(2 * res.cost_state, rel=1e-9)


def test_timeout_and_deterministic_plant():
    sc = make_scenario("gap", 0)
    runs = [fly(sc, FollowPlanner(), compute_scale=0.0, max_time_s=1.0, plant=RotorpyPlant(seed=0))
            for _ in range(2)]
    for r in runs:
        assert r.outcome == "timeout" and not r.reached_goal and r.flight_time_s == pytest.approx(1.0)
        assert len(r.t_s) == 201
    np.testing.assert_array_equal(runs[0].pos_enu_m, runs[1].pos_enu_m)


# ----------------------------------------------------------------------------------------------- files
def test_save_load_recheck_collision(wall_flight, tmp_path):
    res = wall_flight
    out = res.save(tmp_path / "wall")
    assert {p.name for p in out.iterdir()} >= {"flight.json", "trajectory.npz", "world.json"}
    f = load_flight(out)
    assert f["outcome"] == "collision" and f["metrics"]["collision"] is True
    assert f["collision_event"]["obstacle_name"] == "wall"
    assert len(f["solve_times_s"]) == len(res.plans) == f["metrics"]["n_plans"]
    tr = load_trajectory(out)
    np.testing.assert_array_equal(tr["t"], res.t_s)
    np.testing.assert_array_equal(tr["pos_enu"], res.pos_enu_m)
    np.testing.assert_array_equal(tr["quat_wxyz"], res.quat_wxyz)
    w = load_world(out)
    obs, parts = w.polytopes()
    assert [o.name for o in obs] == ["wall"] and len(parts) == len(res.robot_parts)
    for q, r in zip(parts, res.robot_parts, strict=True):
        np.testing.assert_array_equal(q.A, r.A)
        np.testing.assert_array_equal(q.center, r.center)
    raw = json.loads((out / "world.json").read_text())
    assert set(raw["obstacles"][0]) >= {"id", "A", "b"} and set(raw["robot_parts"][0]) >= {"A", "b", "center"}
    # the independent re-check finds the same first collision
    rc = recheck(out)
    assert rc.collision and rc.step == res.collision.step and rc.part == res.collision.part
    assert rc.obstacle_name == "wall" and rc.alpha == pytest.approx(res.collision.alpha, abs=1e-7)
    assert rc.n_samples == len(res.t_s) and not rc.reached_goal
    # strict JSON: non-finite numbers are written as null
    odd = dataclasses.replace(res, options={**res.options, "nan_option": math.nan, "inf_option": np.float64(np.inf)})
    out2 = odd.save(tmp_path / "odd")

    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    cfg = json.loads((out2 / "flight.json").read_text(), parse_constant=no_constants)["config"]
    assert cfg["nan_option"] is None and cfg["inf_option"] is None


def test_recheck_clean_flight_and_tampered_trajectory(gap_flight, tmp_path):
    out = gap_flight.save(tmp_path / "gap")
    rc = recheck(out)
    assert not rc.collision and rc.reached_goal and rc.n_samples == len(gap_flight.t_s)
    # move one sample 0.1 m down at the slot: its lower guard/body now overlaps the lower block
    tr = load_trajectory(out)
    k = int(np.argmin(np.abs(tr["pos_enu"][:, 1] - 4.0)))
    tr["pos_enu"][k, 2] = 0.85
    np.savez(out / "trajectory.npz", **tr)
    rc2 = recheck(out)
    assert rc2.collision and rc2.step == k and rc2.obstacle_name == "gap_lower" and rc2.alpha < 1.0
    # malformed folders are reported with the file and the field
    np.savez(out / "trajectory.npz", t=tr["t"], pos_enu=tr["pos_enu"][:-1], quat_wxyz=tr["quat_wxyz"])
    with pytest.raises(FlightFileError, match="pos_enu has shape"):
        recheck(out)
    (out / "world.json").unlink()
    with pytest.raises(FlightFileError, match="world.json: missing"):
        load_world(out)


def test_flight_recorded_to_rerun(tmp_path):
    rrd = pytest.importorskip("rerun.chunk")
    from flightstack.record import FlightRecorder

    path = tmp_path / "wall.rrd"
    with FlightRecorder(path, background=False) as rec:
        res = fly(make_scenario("wall", 0), FollowPlanner(), compute_scale=0.0, record=rec)
    assert res.outcome == "collision"
    entities: dict[str, int] = {}
    texts: list[str] = []
    for chunk in rrd.RrdReader(path).stream():
        entities[chunk.entity_path] = entities.get(chunk.entity_path, 0) + chunk.num_rows
        if chunk.entity_path == "/events":
            rb = chunk.to_record_batch()
            for name in rb.schema.names:
                if name.endswith("Text") or name.endswith(":text"):
                    texts.extend(str(x) for x in rb.column(name).to_pylist())
    assert {"/world/vehicle", "/world/plan", "/world/obstacles/wall", "/world/reference"} <= set(entities)
    assert entities["/world/plan"] == len(res.plans)
    assert any("collision" in t for t in texts), texts


# ----------------------------------------------------------------------------------------------- real planner
def _real_planner():
    registry = pytest.importorskip("flightstack.planners.registry", reason="planner registry not available yet")
    # the default planner with compute budgets that never bind (iteration caps decide): with compute_scale=0 the
    # flight then does not depend on this machine's load (the 80 ms default budget cut the ADMM to 2-3 iterations
    # at load 5-10 on 2 cores and made the outcome load-dependent)
    return registry.make_planner("scale_admm", budget_s=30.0, escape_budget_s=30.0)


# These flights check what the planner can do, not how fast this machine is: compute_scale=0 (its compute time
# is not flown as latency). Flights with honest latency (compute_scale=1) are benchmarks (`flightstack bench`),
# since their outcome depends on the computer (the project's rule: no speed assertions in tests).
@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_world_real_planner_reaches_goal(seed, tmp_path):
    planner = _real_planner()
    res = fly(make_scenario("paper", seed), planner, compute_scale=0.0)
    out = res.save(tmp_path / f"paper{seed}")
    assert res.success, res.summary_text()
    rc = recheck(out)
    assert not rc.collision and rc.reached_goal
    assert res.nav_time_s < 40.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["wall", "gap", "corridor"])
def test_small_scenarios_real_planner(name):
    res = fly(make_scenario(name, 0), _real_planner(), compute_scale=0.0)
    assert res.success, res.summary_text()

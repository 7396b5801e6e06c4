"""ReferenceGovernor: re-timing of the time-indexed reference for a vehicle that fell behind."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.planners.base import Reference
from flightstack.planners.reference_governor import ReferenceGovernor, reference_window


def _straight(speed: float = 4.0, duration: float = 20.0) -> Reference:
    t = np.arange(0.0, duration + 1e-9, 0.1)
    pos = np.stack([np.zeros_like(t), speed * t, np.ones_like(t)], 1)
    return Reference(t, pos, np.tile([0.0, speed, 0.0], (len(t), 1)), np.full(len(t), 0.3))


REF = _straight()


def test_on_track_the_reference_is_real_time() -> None:
    g = ReferenceGovernor(lead_s=0.5)
    for k in range(50):
        t = 0.1 * k
        assert g.time_for(REF, t, np.array([0.0, 4.0 * t, 1.0])) == pytest.approx(t, abs=1e-9)
    assert g.delay_s == pytest.approx(0.0, abs=1e-9)


def test_a_stuck_vehicle_keeps_the_reference_at_most_lead_ahead_and_never_backwards() -> None:
    g = ReferenceGovernor(lead_s=0.5)
    stuck = np.array([0.3, 8.0, 1.0])  # at the reference's t = 2 s, then held there (a wall)
    taus = [g.time_for(REF, 0.1 * k, stuck if 0.1 * k >= 2.0 else np.array([0.0, 0.4 * k, 1.0])) for k in range(80)]
    assert max(taus) <= 2.0 + 0.5 + 1e-9  # projection (2 s) + lead
    assert all(b >= a - 1e-12 for a, b in zip(taus, taus[1:], strict=False))  # monotone
    assert g.delay_s == pytest.approx(7.9 - 2.5, abs=0.06)
    # the vehicle moves on: the reference advances at the real-time rate from where it was (time lost stays lost)
    t_a = g.time_for(REF, 8.0, np.array([0.0, 10.2, 1.0]))
    t_b = g.time_for(REF, 8.1, np.array([0.0, 10.6, 1.0]))
    assert t_b - t_a == pytest.approx(0.1, abs=1e-9)
    # the window the planner sees starts there, with the reference's own speed (no sprint)
    w = reference_window(REF, 8.2, 0.1, 17, 0.0, g, np.array([0.0, 11.0, 1.0]))
    assert w[0, 1] == pytest.approx(4.0 * g._tau, abs=1e-9)
    assert np.allclose(w[:, 4], 4.0)


def test_no_delay_is_reported_for_the_time_spent_at_the_reference_end() -> None:
    """A vehicle that flew the reference on time and hovers at its end has lost no time (the real-time reference
    stops there too); one that is still behind when the reference ends reports what it has left to catch up."""
    g = ReferenceGovernor(lead_s=0.5)
    end = REF.pos_enu_m[-1]
    for k in range(260):  # 26 s: on time to the end (20 s), then 6 s at the end
        t = 0.1 * k
        g.time_for(REF, t, np.array([0.0, 4.0 * min(t, 20.0), 1.0]) if t < 20.0 else end)
    assert g.delay_s == pytest.approx(0.0, abs=1e-9)
    late = ReferenceGovernor(lead_s=0.5)
    for k in range(260):  # held at y = 40 m (reference t = 10 s) from t = 10 s on
        t = 0.1 * k
        late.time_for(REF, t, np.array([0.0, 4.0 * min(t, 10.0), 1.0]))
    assert late.delay_s == pytest.approx(20.0 - 10.5, abs=0.06)  # the end minus (projection + lead)


def test_off_time_restart_and_a_new_reference_start_fresh() -> None:
    g = ReferenceGovernor(lead_s=0.5)
    g.time_for(REF, 5.0, np.array([0.0, 2.0, 1.0]))
    # time went backwards (a new flight without reset): projection over the whole path, capped at real time
    assert g.time_for(REF, 1.0, np.array([0.0, 4.0, 1.0])) == pytest.approx(1.0, abs=1e-9)
    other = _straight(speed=2.0)
    assert g.time_for(other, 3.0, np.array([0.0, 6.0, 1.0])) == pytest.approx(3.0, abs=1e-9)
    g.reset()
    assert g.delay_s == 0.0


def test_off_is_the_paper_time_indexed_reference() -> None:
    g = ReferenceGovernor(lead_s=None)
    assert g.time_for(REF, 7.3, np.array([0.0, 0.0, 1.0])) == 7.3
    w = reference_window(REF, 7.3, 0.1, 5, 0.3 + 2 * math.tau, g, np.zeros(3))
    np.testing.assert_allclose(w[:, 1], 4.0 * (7.3 + 0.1 * np.arange(5)))
    assert w[0, 8] == pytest.approx(0.3 + 2 * math.tau)  # yaw unwrapped to the current branch


@pytest.mark.parametrize("kw, field", [({"lead_s": -1.0}, "lead_s"), ({"lead_s": math.nan}, "lead_s"),
                                       ({"search_back_s": 0.0}, "search_back_s"), ({"step_s": math.inf}, "step_s"),
                                       ({"pace_gain": -0.1}, "pace_gain"), ({"pace_gain": True}, "pace_gain"),
                                       ({"min_pace": 0.0}, "min_pace"), ({"min_pace": 1.5}, "min_pace"),
                                       ({"pace_tau_s": 0.0}, "pace_tau_s")])
def test_bad_settings_name_the_field(kw, field) -> None:
    with pytest.raises(ValueError, match=rf"ReferenceGovernor\.{field}: .*expected"):
        ReferenceGovernor(**kw)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.3), st.floats(-3.0, 3.0), st.floats(-2.0, 2.0)), min_size=2, max_size=40))
def test_property_bounded_lead_monotone_never_behind_the_vehicle_nor_ahead_of_time_and_vehicle(steps) -> None:
    g = ReferenceGovernor(lead_s=0.4)
    t, y, prev = 0.0, 0.0, None
    for dt, dy, dx in steps:
        t += dt
        y = max(0.0, y + dy)
        p = np.array([dx, y, 1.0])
        tau = g.time_for(REF, t, p)
        # ahead of real time only where the vehicle is (or was: the reference time never runs backwards)
        assert tau <= max(t, y / 4.0 + 0.05, prev if prev is not None else 0.0) + 1e-12
        assert tau >= min(y / 4.0, 20.0) - 0.05 - 1e-9  # never behind the vehicle's projection (grid 0.05 s)
        if prev is not None:
            assert tau >= prev - 1e-12
        # never more than lead ahead of the vehicle's projection (the straight path: y / 4), unless monotonicity
        # holds it where it already was
        assert tau <= max(y / 4.0 + 0.4 + 0.05, prev if prev is not None else 0.0) + 1e-9
        prev = tau


@pytest.mark.parametrize("name", ["scale_admm", "obca", "rda"])
def test_every_planner_governs_its_reference_by_default_and_can_switch_it_off(name) -> None:
    """The benchmark's three methods see the same reference: each planner's default governs it (a vehicle still at
    the start 3 s into the reference is chased from at most DEFAULT_LEAD_S ahead), ``reference_lead_s=None`` is the
    paper's time-indexed reference, and ``reset()`` forgets the flight."""
    from flightstack.planners.base import VehicleState
    from flightstack.planners.reference_governor import DEFAULT_LEAD_S
    from flightstack.planners.registry import make_planner

    state = VehicleState(t_s=3.0, pos_enu_m=np.array([0.0, 0.0, 1.0]), vel_enu_mps=np.zeros(3), rpy_rad=np.zeros(3))
    for lead, delay in ((DEFAULT_LEAD_S, 3.0 - DEFAULT_LEAD_S), (None, 0.0)):
        planner = make_planner(name) if lead == DEFAULT_LEAD_S else make_planner(name, reference_lead_s=None)
        assert planner.config.reference_lead_s == lead
        plan = planner.plan(state, REF, [])
        assert np.all(np.isfinite(plan.states))
        assert planner.governor.delay_s == pytest.approx(delay, abs=0.06)  # the projection's 0.05 s grid
        planner.reset()
        assert planner.governor.delay_s == 0.0


@pytest.mark.parametrize("cls_path", ["flightstack.planners.scale_admm.ScaleADMMConfig",
                                      "flightstack.planners.obca.OBCAConfig", "flightstack.planners.rda.RDAConfig"])
@pytest.mark.parametrize("bad", [-0.5, math.inf, True, "0.5"])
def test_planner_configs_reject_a_bad_lead_naming_the_field(cls_path, bad) -> None:
    import importlib

    mod, cls = cls_path.rsplit(".", 1)
    config = getattr(importlib.import_module(mod), cls)
    with pytest.raises(ValueError, match=rf"{cls}\.reference_lead_s: .*expected None or a finite number >= 0"):
        config(reference_lead_s=bad)


def test_a_vehicle_carried_on_past_the_reference_resumes_from_its_projection() -> None:
    """After a link loss or a telemetry freeze the vehicle may be ahead of the real-time reference: the reference
    time jumps to its projection (the plan goes on from where it is), never pulling it back."""
    g = ReferenceGovernor(lead_s=0.5)
    for k in range(20):  # on time to t = 1.9 s (y = 7.6 m)
        g.time_for(REF, 0.1 * k, np.array([0.0, 0.4 * k, 1.0]))
    tau = g.time_for(REF, 2.0, np.array([0.0, 14.0, 1.0]))  # carried on to y = 14 m (reference t = 3.5 s)
    assert tau == pytest.approx(3.5, abs=0.05)
    w = reference_window(REF, 2.1, 0.1, 17, 0.0, g, np.array([0.0, 14.4, 1.0]))
    assert w[0, 1] >= 14.4 - 0.2 and np.all(np.diff(w[:, 1]) > 0)  # from the vehicle on, forward


def test_late_plans_slow_the_reference_in_proportion_and_it_recovers() -> None:
    """Plans stopped at the compute deadline lower the pace (the window is the reference flown slower: positions
    and velocities scaled); on-time plans bring it back to 1. Without a gain the pace stays 1."""
    g = ReferenceGovernor(lead_s=0.5, pace_gain=0.5, min_pace=0.5, pace_tau_s=1.0)
    y = 0.0
    for k in range(60):  # 6 s of late plans, the vehicle on the (slowed) reference
        t = 0.1 * k
        w = reference_window(REF, t, 0.1, 17, 0.0, g, np.array([0.0, y, 1.0]))
        g.note_plan(t, late=True)
        y = w[1, 1]
    assert g.pace == pytest.approx(0.5, abs=0.02)
    assert np.allclose(w[:, 4], 4.0 * g.pace, atol=0.05)  # flown at half the reference speed
    assert np.allclose(np.diff(w[:, 1]), 0.1 * 4.0 * g.pace, atol=0.02)
    assert y < 0.75 * 4.0 * 6.0  # well behind where the real-time reference is (24 m)
    half = ReferenceGovernor(lead_s=0.5, pace_gain=0.5)
    for k in range(100):  # every other plan late: pace ~ 1 - 0.5 * 0.5
        half.note_plan(0.1 * k, late=k % 2 == 0)
    assert half.pace == pytest.approx(0.75, abs=0.03)
    for k in range(60, 120):
        g.note_plan(0.1 * k, late=False)
    assert g.pace > 0.99
    off = ReferenceGovernor(lead_s=0.5)  # pace_gain 0 (the class default)
    for k in range(30):
        off.note_plan(0.1 * k, late=True)
    assert off.pace == 1.0


def test_the_pace_loss_counts_the_slowed_time_not_a_stall() -> None:
    """``pace_loss_s`` (the onboard mission limit grows by it) integrates ``1 - pace``: 4 s at pace 0.5 lose 2 s of
    reference time; a vehicle held at a wall at pace 1 loses reference time (``delay_s``) but no pace time; nothing
    after the reference's end."""
    g = ReferenceGovernor(lead_s=0.5, pace_gain=1.0, min_pace=0.5, pace_tau_s=1e-3)  # pace 0.5 at once
    y = 0.0
    for k in range(41):
        t = 0.1 * k
        g.note_plan(t, late=True)
        w = reference_window(REF, t, 0.1, 17, 0.0, g, np.array([0.0, y, 1.0]))
        y = w[1, 1]
    assert g.pace == pytest.approx(0.5)
    assert g.pace_loss_s == pytest.approx(2.0, abs=0.06)
    assert g.delay_s == pytest.approx(g.pace_loss_s, abs=0.1)  # the vehicle kept up with the slowed reference
    stall = ReferenceGovernor(lead_s=0.5)
    for k in range(80):  # held at y = 8 m from t = 2 s on
        stall.time_for(REF, 0.1 * k, np.array([0.0, min(0.4 * k, 8.0), 1.0]))
    assert stall.delay_s > 5.0 and stall.pace_loss_s == 0.0
    end = ReferenceGovernor(lead_s=0.5, pace_gain=1.0, min_pace=0.5, pace_tau_s=1e-3)
    for k in range(300):  # 30 s, the reference ends at 20 s
        end.note_plan(0.1 * k, late=True)
        end.time_for(REF, 0.1 * k, REF.pos_enu_m[-1])
    assert end.pace_loss_s == pytest.approx(0.5 * 20.0, abs=0.06)
    end.reset()
    assert end.pace_loss_s == 0.0


def test_the_supervisor_slows_the_reference_after_deadline_plans() -> None:
    """Under the supervisor the pace follows the optimizer's DEADLINE statuses (a budget too small for the ADMM
    to converge); the plan records the pace it was planned at."""
    from flightstack.geometry import Polytope
    from flightstack.planners.base import VehicleState
    from flightstack.planners.registry import make_planner

    box = [Polytope.box((0.5, 0.5, 1.0), (0.6, 6.0, 1.0), name="box")]
    # safe_stop off: a plan without a safe stop slows the reference too (tests/test_supervisor.py), here only the
    # deadline share is under test
    tight = make_planner("scale_admm", budget_s=1e-4, reference_pace_gain=0.5, safe_stop=False)
    ok = make_planner("scale_admm", budget_s=30.0, reference_pace_gain=0.5, safe_stop=False)
    for planner in (tight, ok):
        s = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0, 0], float)
        for k in range(15):
            plan = planner.plan(VehicleState(0.1 * k, s[0:3], s[3:6], s[6:9]), REF, box)
            s = plan.states[1].copy()
    assert make_planner("scale_admm").optimizer.config.reference_pace_gain == 0.0  # the default: off
    assert plan.info["reference_pace"] == 1.0 and ok.governor.pace == 1.0
    assert tight.governor.pace < 0.65

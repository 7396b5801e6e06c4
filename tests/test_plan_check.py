"""flightstack.plan_check.plan_problem: the one plan validator's contract, rule by rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.plan_check import plan_problem
from flightstack.types import Plan, PlanStatus


def _plan(status=PlanStatus.CONVERGED, n=5, min_alpha=2.0, **kw) -> Plan:
    return Plan(t0_s=kw.get("t0_s", 0.0), dt_s=kw.get("dt_s", 0.1), states=kw.get("states", np.zeros((n, 9))),
                inputs=kw.get("inputs", np.zeros((n - 1, 4))), status=status, min_alpha=min_alpha, message="m")


@pytest.mark.parametrize("status", [s for s in PlanStatus if s != PlanStatus.FAILED])
def test_every_status_but_failed_is_usable(status):
    assert plan_problem(_plan(status), 1.0) is None


@pytest.mark.parametrize(
    ("plan", "message"),
    [
        (None, "not a Plan (NoneType)"),
        ({"states": []}, "not a Plan (dict)"),
        (_plan(status=17), "unknown status 17"),
        (_plan(PlanStatus.FAILED), "planner failed: m"),
        (_plan(states=np.zeros((1, 9))), "malformed or non-finite states (1, 9)"),
        (_plan(states=np.zeros((5, 8))), "malformed or non-finite states (5, 8)"),
        (_plan(states=np.full((5, 9), np.inf)), "malformed or non-finite states (5, 9)"),
        (_plan(dt_s=0.0), "bad timing t0=0.0 dt=0.0"),
        (_plan(t0_s=math.nan), "bad timing t0=nan dt=0.1"),
        (_plan(min_alpha=0.99), "unsafe: min alpha* 0.990 < 1"),
    ],
)
def test_each_rule_names_what_is_wrong(plan, message):
    assert plan_problem(plan, 1.0) == message


def test_safety_threshold_applies_to_optimizer_plans_only():
    assert plan_problem(_plan(PlanStatus.FALLBACK_BRAKE, min_alpha=0.5), 1.0) is None
    assert plan_problem(_plan(PlanStatus.FALLBACK_SHIFTED, min_alpha=0.5), 1.0) is None
    assert plan_problem(_plan(PlanStatus.TRUNCATED, min_alpha=0.5), 1.0) is not None
    assert plan_problem(_plan(min_alpha=math.nan), 1.0) is None  # not evaluated
    assert plan_problem(_plan(min_alpha=0.5)) is None  # no threshold by default


def test_inputs_checked_only_when_asked():
    bad = _plan(inputs=np.zeros((5, 4)))
    assert plan_problem(bad, 1.0) is None
    assert plan_problem(bad, check_inputs=True) == "malformed or non-finite inputs (5, 4)"
    nan_u = _plan(inputs=np.full((4, 4), np.nan))
    assert plan_problem(nan_u, check_inputs=True) == "malformed or non-finite inputs (4, 4)"
    assert plan_problem(_plan(), check_inputs=True) is None

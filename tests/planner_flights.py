"""Test helper shared by the planner tests: fly a planner's own prediction model in receding horizon."""

from __future__ import annotations

import numpy as np
import torch

from flightstack.planners.base import VehicleState


def receding_horizon(planner, scenario, n_steps: int, t0: float = 0.0):
    """Fly the prediction model itself (first input of each plan) from the scenario's start (``t0 = 0``) or its
    reference state at ``t0``; returns the plans and the final state."""
    s = np.zeros(9)
    if t0 == 0.0:
        s[:3] = scenario.start_enu_m
    else:
        s[:6] = scenario.reference.window(t0, 0.1, 1)[0, :6]
    plans, t = [], t0
    for _ in range(n_steps):
        plan = planner.plan(VehicleState(t, s[:3].copy(), s[3:6].copy(), s[6:9].copy()), scenario.reference,
                            scenario.obstacles)
        plans.append(plan)
        s = planner.model.step(torch.tensor(s), torch.tensor(plan.inputs[0])).numpy()
        t = round(t + 0.1, 9)
    return plans, s

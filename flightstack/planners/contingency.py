"""The committed trajectory: the last plan sent, which the fallback chain (:mod:`flightstack.planners.fallback`)
continues by braking from its end (:func:`with_stop`) and samples at a later tick (:meth:`CommittedTrajectory.
remainder`): the states the autopilot was tracking, shifted to now."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightstack.models import QuadrotorModel
from flightstack.planners.safety import brake_trajectory

__all__ = ["CommittedTrajectory", "with_stop"]


def with_stop(
    model: QuadrotorModel, states: np.ndarray, inputs: np.ndarray, j: int, n_brake: int
) -> tuple[np.ndarray, np.ndarray]:
    """``states (T+1, 9)`` / ``inputs (T, 4)`` followed up to step ``j`` (0 <= j <= T), then ``n_brake`` steps of
    :func:`~flightstack.planners.safety.brake_trajectory` from ``states[j]``: ``(j + n_brake + 1, 9)`` states and
    ``(j + n_brake, 4)`` inputs (dynamically consistent with the model when ``states`` is)."""
    T = inputs.shape[0]
    if not (0 <= j <= T) or n_brake < 0:
        raise ValueError(f"with_stop: j={j} (expected 0..{T}), n_brake={n_brake} (expected >= 0)")
    xs_b, us_b = brake_trajectory(model, states[j], n_brake)
    return np.concatenate([states[: j + 1], xs_b[1:]]), np.concatenate([inputs[:j], us_b])


@dataclass(frozen=True)
class CommittedTrajectory:
    """The last trajectory sent, through its braking stop: ``states (K+1, 9)`` and ``inputs (K, 4)`` from
    ``t0_s`` at ``dt_s``."""

    t0_s: float
    dt_s: float
    states: np.ndarray
    inputs: np.ndarray

    def extended(self, model: QuadrotorModel, n_states: int) -> CommittedTrajectory:
        """This trajectory with a braking tail (:func:`with_stop` from its last state) so that it holds at least
        ``n_states`` states; itself when it already does."""
        K = self.inputs.shape[0]
        missing = n_states - (K + 1)
        if missing <= 0:
            return self
        st, u = with_stop(model, self.states, self.inputs, K, missing)
        return CommittedTrajectory(self.t0_s, self.dt_s, st, u)

    def remainder(
        self, t_s: float, n_states: int, hover_input: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, int] | None:
        """What is left of it at ``t_s``: ``(states (>= n_states, 9), inputs, k)``, the states sampled at
        ``t_s + i dt_s`` (linear between its samples, as a setpoint is interpolated, so the setpoint does not jump when
        ``t_s`` falls between two steps), the inputs from step ``k`` (the step nearest ``t_s``); padded beyond its end
        by its last position at rest (zero velocity, hover input); None when ``t_s`` is before its start or past its
        end."""
        k_f = (t_s - self.t0_s) / self.dt_s
        k = int(round(k_f))
        if abs(k_f - k) < 1e-6:  # on a sample (up to the float error of the time difference)
            k_f = float(k)
        K = self.states.shape[0] - 1
        if k < 0 or k >= K:
            return None
        n_avail = int(math.floor(K - max(k_f, 0.0) + 1e-9)) + 1  # samples t_s + i dt_s inside it
        pos = np.clip(k_f + np.arange(n_avail), 0.0, float(K))
        i0 = np.minimum(np.floor(pos).astype(int), K - 1)
        w = (pos - i0)[:, None]
        st = (1.0 - w) * self.states[i0] + w * self.states[i0 + 1]
        u = self.inputs[k:].copy()
        missing = n_states - st.shape[0]
        if missing > 0:
            rest = st[-1].copy()
            rest[3:6] = 0.0
            st = np.concatenate([st, np.repeat(rest[None], missing, 0)])
        missing_u = st.shape[0] - 1 - u.shape[0]
        if missing_u > 0:
            u = np.concatenate([u, np.repeat(np.asarray(hover_input, float)[None], missing_u, 0)])
        return st, u[: st.shape[0] - 1], k

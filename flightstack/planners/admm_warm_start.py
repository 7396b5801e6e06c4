"""Warm start of the proposed optimizer across MPC steps: the previous iterate (states, inputs, duals, multipliers,
Lemke bases, active set) shifted by the elapsed steps and remapped by obstacle identity
(:func:`~flightstack.planners.obstacle_select.obstacle_keys`); a cold iterate is hover inputs rolled out from the
measured state with zero multipliers."""

from __future__ import annotations

import numpy as np
import torch

from flightstack.planners.admm_iteration import ADMMGeometry, ADMMState, shift_time
from flightstack.planners.safety import rollout_np

__all__ = ["WarmStart"]


class WarmStart:
    """Initial iterates of :class:`~flightstack.planners.scale_admm.ScaleADMMOptimizer` (a mixin; ``_warm`` is the
    iterate the supervisor handed back)."""

    def _cold_iterate(self, s0: torch.Tensor, geom: ADMMGeometry, keys: tuple[str, ...]) -> ADMMState:
        """Hover inputs rolled out from the measured state, zero multipliers."""
        T = self.horizon
        tk = {"dtype": self.dtype, "device": self.device}
        u_np = np.tile(self.model.hover_input().numpy(), (T, 1))
        s = torch.as_tensor(rollout_np(self.model, s0.detach().cpu().numpy(), u_np), **tk)
        u = torch.as_tensor(u_np, **tk)
        return ADMMState(
            states=s,
            inputs=u,
            zeta=torch.zeros((geom.N, geom.M, T), **tk),
            xi=torch.zeros((geom.N, geom.M, T, 3), **tk),
            keys=tuple(keys),
            no=geom.no,
        )

    def _initial_iterate(self, s0: torch.Tensor, t_s: float, geom: ADMMGeometry, keys: tuple[str, ...]) -> ADMMState:
        """Warm start: shift the previous iterate by the elapsed steps and remap its obstacles by key."""
        w = self._warm
        T = self.horizon
        k = -1 if w is None else int(round((t_s - w.t0_s) / self.dt_s))
        if w is None or not self.config.warm_start or k < 0 or k >= T or w.states.shape[0] != T + 1:
            return self._cold_iterate(s0, geom, keys)
        tk = {"dtype": self.dtype, "device": self.device}
        # the shifted tail holds the last input; re-rolled from the measured state so that the guess is
        # dynamically consistent (the QP linearises about it)
        inputs = shift_time(w.inputs, k, 0).clone()
        states = torch.as_tensor(rollout_np(self.model, s0.detach().cpu().numpy(), inputs.detach().cpu().numpy()), **tk)
        zeros = {"zeta": torch.zeros((geom.N, geom.M, T), **tk), "xi": torch.zeros((geom.N, geom.M, T, 3), **tk)}
        it = ADMMState(states=states, inputs=inputs, zeta=zeros["zeta"], xi=zeros["xi"], keys=tuple(keys), no=geom.no)
        old = {key: m for m, key in enumerate(w.keys)}
        new_idx = [m for m, key in enumerate(keys) if key in old]
        if not new_idx:
            return it
        src = torch.tensor([old[keys[m]] for m in new_idx], device=self.device)
        dst = torch.tensor(new_idx, device=self.device)
        zeta = shift_time(w.zeta, k, 2)
        xi = shift_time(w.xi, k, 2)
        it.zeta[:, dst] = zeta[:, src]
        it.xi[:, dst] = xi[:, src]
        if w.lam is not None and w.no == geom.no and w.basis is not None:
            N, M, nr, no = geom.N, geom.M, geom.nr, geom.no
            n = nr + no + 1
            lam = torch.zeros((N, M, T, nr), **tk)
            mu = torch.zeros((N, M, T, no), **tk)
            gamma = torch.zeros((N, M, T), **tk)
            lam[:, dst] = shift_time(w.lam, k, 2)[:, src]
            mu[:, dst] = shift_time(w.mu, k, 2)[:, src]
            gamma[:, dst] = shift_time(w.gamma, k, 2)[:, src]
            basis = torch.full((N, M, T, n), -1, dtype=torch.int64, device=self.device)
            wb = shift_time(w.basis.reshape(N, -1, T, n), k, 2)
            basis[:, dst] = wb[:, src]
            it.lam, it.mu, it.gamma = lam, mu, gamma
            it.basis = basis.reshape(N * M * T, n)  # rows of new obstacles stay -1 (cold Lemke)
        if w.active_mask is not None:
            N, M = geom.N, geom.M
            am = torch.zeros((N, M, T), dtype=torch.bool, device=self.device)
            am[:, dst] = shift_time(w.active_mask.reshape(N, -1, T), k, 2)[:, src]
            it.active_mask = am.reshape(-1)
        return it

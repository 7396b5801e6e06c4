"""Local-minimum escape of the proposed planner (beyond the paper).

MPC with a time-indexed reference stalls in front of an obstacle straight on the reference (the ``wall`` scenario:
the vehicle presses against the wall until the timeout). When ``escape_after`` consecutive plans end more than
``escape_lag_m`` from the reference's end and progress less than ``escape_progress_m`` over the horizon while the
vehicle moved less than ``escape_motion_m`` (or the plan itself is unusable while stalled), the optimizer also solves
detour guesses around the obstacle that limits the plan (left, right, up, down by the smallest offset that clears
its vertices, then forward past it; each a dynamically consistent QP rollout, then ``escape_iterations`` ADMM
iterations with the true reference) and returns the cheapest safe one when its tracking cost beats ``escape_gain``
times the plan's own. The next steps warm-start from it, so the detour is kept.

The escape shares ``budget_s``: on a tick where it can fire the plain ADMM stops at ``1 - escape_share`` of the
budget and the candidates split the rest, each given at least the time of one iteration and its check (rotating
order across ticks when time runs out). When a blocked tick had no time left for a candidate, the next
tick runs the candidates first (against the warm start, the previous plan shifted) and the plain ADMM gets what is
left. (Before, the plain ADMM always went first: with a hog on one of 2 cores its iterations took ~20 ms, nothing was
left for a candidate on any tick, and the wall flight held 30 s in front of the wall.)

A plan the exact check rejects counts as stalled while the vehicle is far from the goal (the vehicle flies a
fallback, not that plan): an ADMM that keeps proposing a path through the wall blocks the vehicle as surely as
one that stops in front of it.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

from flightstack.geometry import Polytope
from flightstack.planners.admm_iteration import ADMMGeometry, ADMMStats
from flightstack.planners.safety import SafetyReport, rollout_np

logger = logging.getLogger(__name__)

__all__ = ["LocalMinimumEscape"]


class LocalMinimumEscape:
    """The escape of :class:`~flightstack.planners.scale_admm.ScaleADMMOptimizer` (a mixin: it uses the
    optimizer's ADMM, check and stall history ``_stall_pos``, ``_escape_pending``, ``_escape_next``)."""

    def _stalled(self, states: np.ndarray | None, s_ref: np.ndarray, s0: np.ndarray) -> bool:
        """The plan makes no progress toward the reference: its end is more than ``escape_lag_m`` from the
        reference's end and it moves less than ``escape_progress_m`` toward it over the horizon (no plan: stalled
        when the vehicle itself is that far behind)."""
        cfg = self.config
        goal = s_ref[-1, 0:3]
        to_goal = goal - s0[0:3]
        dist = float(np.linalg.norm(to_goal))
        if dist <= cfg.escape_lag_m:
            return False
        if states is None:
            return True
        end = states[-1, 0:3]
        progress = float(np.dot(end - s0[0:3], to_goal / dist))
        return float(np.linalg.norm(goal - end)) > cfg.escape_lag_m and progress < cfg.escape_progress_m

    def _stall_update(self, states: np.ndarray | None, usable: bool, s_ref: np.ndarray, s0: np.ndarray) -> bool:
        """Record this tick's plan in the stall history; True when the escape should fire.

        Stalled: the plan (``states``, None when the ADMM failed) makes no progress (:meth:`_stalled`), or it is
        unusable (the exact check rejected it: the vehicle flies a fallback instead) while the vehicle is far from
        the goal. Fires when the vehicle is blocked (``escape_after`` stalled plans in a row while it moved less
        than ``escape_motion_m``), or at once when a plan that makes no progress is also unusable."""
        cfg = self.config
        plan_stalled = self._stalled(states, s_ref, s0)
        stalled = plan_stalled or (not usable and self._stalled(None, s_ref, s0))
        if not stalled:
            self._stall_pos.clear()
            self._escape_pending = False
            return False
        self._stall_pos.append(s0[0:3].copy())
        blocked = len(self._stall_pos) >= cfg.escape_after and float(
            np.linalg.norm(self._stall_pos[-1] - self._stall_pos[-cfg.escape_after])
        ) < cfg.escape_motion_m
        return blocked or (plan_stalled and not usable)

    def _may_block(self, s0: np.ndarray) -> bool:
        """This tick's plan would make the vehicle count as blocked if it stalls too: ``escape_after - 1`` stalled
        plans in a row before it, with the vehicle within ``escape_motion_m`` of where the first of them began."""
        cfg = self.config
        k = cfg.escape_after - 1
        if k == 0:
            return True
        if len(self._stall_pos) < k:
            return False
        return float(np.linalg.norm(s0[0:3] - self._stall_pos[-k])) < cfg.escape_motion_m

    def _escape_guides(self, s0: np.ndarray, s_ref: np.ndarray, obstacle: Polytope) -> list[tuple[str, np.ndarray]]:
        """Detour guides around the blocking ``obstacle``: for each of left, right, up (and down when there is
        room), the smallest sideways offset that clears the obstacle's vertices by the body radius plus
        ``escape_clearance_m``, reached over the first half of the horizon, then forward past the obstacle over the
        second half. Returns (label, s_guide (T+1, 9)) for the offsets within ``escape_max_offset_m``."""
        cfg = self.config
        T = self.horizon
        p0 = s0[0:3]
        to_goal = s_ref[-1, 0:3] - p0
        fwd = np.array([to_goal[0], to_goal[1], 0.0])
        if np.linalg.norm(fwd) < 1e-6:
            fwd = np.array([s0[3], s0[4], 0.0])
        if np.linalg.norm(fwd) < 1e-6:
            return []
        fwd /= np.linalg.norm(fwd)
        left = np.array([-fwd[1], fwd[0], 0.0])
        up = np.array([0.0, 0.0, 1.0])
        V = obstacle.vertices() - p0  # (k, 3)
        pad = self._r_body + cfg.obstacle_inflation_m + cfg.escape_clearance_m
        depth = max(float((V @ fwd).max()) + pad, 0.5)
        half = max(T // 2, 1)
        w_side = np.minimum(np.arange(T + 1) / half, 1.0)
        w_fwd = np.clip((np.arange(T + 1) - half) / max(T - half, 1), 0.0, 1.0)
        out = []
        for label, d in (("left", left), ("right", -left), ("up", up), ("down", -up)):
            offset = max(float((V @ d).max()) + pad, cfg.escape_clearance_m)
            if offset > cfg.escape_max_offset_m:
                continue
            if label == "down" and p0[2] - offset < cfg.escape_min_z_m:
                continue
            g = s_ref.copy()
            g[:, 0:3] = p0 + np.outer(w_side * offset, d) + np.outer(w_fwd * depth, fwd)
            g[:-1, 3:6] = np.diff(g[:, 0:3], axis=0) / self.dt_s
            g[-1, 3:6] = g[-2, 3:6]
            g[:, 6:8] = 0.0
            out.append((label, g))
        return out

    def _escape_from_warm_start(self, it, s0: torch.Tensor, s0_np: np.ndarray, s_ref: np.ndarray,
                                geom: ADMMGeometry, chosen: list[Polytope], keys: tuple[str, ...], stats: ADMMStats,
                                deadline_s: float):
        """The escape before the plain ADMM (a tick after a blocked one ran out of time for its candidates): the
        plan to beat is the warm start ``it`` rolled out (the previous plan shifted), checked exactly. Returns what
        :meth:`_escape` returns."""
        inputs = it.inputs.detach().cpu().numpy()
        states = rollout_np(self.model, s0_np, inputs)
        report = self._check(states, geom)
        own_cost = self.tracking_cost(states, inputs, s_ref) if report.safe else math.inf
        return self._escape(s0, s0_np, s_ref, geom, chosen, keys, report, stats, own_cost, deadline_s,
                            guarantee_one=True)

    def _escape(
        self,
        s0: torch.Tensor,
        s0_np: np.ndarray,
        s_ref: np.ndarray,
        geom: ADMMGeometry,
        chosen: list[Polytope],
        keys: tuple[str, ...],
        report: SafetyReport | None,
        stats: ADMMStats,
        own_cost: float,
        deadline_s: float,
        guarantee_one: bool = False,
    ):
        """Try the detour guides of :meth:`_escape_guides` around the obstacle that limits the plan as initial
        guesses: one obstacle-free QP toward the guide (a dynamically consistent guess), then up to
        ``escape_iterations`` ADMM iterations with the true reference and cold multipliers. Returns the safe
        candidate with the lowest tracking cost if it beats ``escape_gain * own_cost``, else None.

        All of it ends before ``deadline_s`` (the plan() call's budget, less a reserve for the fallback): each
        candidate gets an equal share of the time left (at most ``escape_budget_s``); the guides are tried in
        rotating order, so those skipped for lack of time come first on the next blocked tick. (Continuing an
        unfinished candidate on the next tick from its shifted iterate was tried: in front of the wall the
        continued candidates turned unsafe while fresh ones with 1-2 iterations were already safe.)

        ``guarantee_one`` (the tick after one that had no time for any candidate): the first candidate runs even past
        the deadline, for one iteration and its check. On a starved CPU the call's setup alone can use the budget,
        and without this the vehicle held in front of the wall with "no time left" on every tick (wall + hog run 95,
        297 ticks in 30 s); the overrun of about one iteration and one check comes only on blocked ticks, where the
        vehicle is not moving on."""
        cfg = self.config
        if report is not None and report.worst is not None and report.worst[1] < len(chosen):
            j = report.worst[1]
        else:  # the obstacle nearest to the vehicle
            dists = [float(np.linalg.norm(ob.vertices().mean(0) - s0_np[0:3])) for ob in chosen]
            j = int(np.argmin(dists))
        best = None
        best_cost = cfg.escape_gain * own_cost
        tried = []
        guides = self._escape_guides(s0_np, s_ref, chosen[j])
        n = len(guides)
        start = self._escape_next % n if n else 0
        order = [guides[(start + m) % n] for m in range(n)]
        check_s = self._check_time_s()
        iter_s = float(np.median(self._iter_times)) if self._iter_times else 0.005
        # room for the fallback (shifted plan, then brake: two checks) when the plan itself is unsafe
        end_s = deadline_s - (2.0 * check_s if not math.isfinite(own_cost) else 0.0)
        n_tried = 0
        for m, (label, guide) in enumerate(order):
            t_c = time.perf_counter()
            left = end_s - t_c
            if left < iter_s + check_s and not (guarantee_one and m == 0):  # no time for even one: next tick
                tried.append(f"{', '.join(g[0] for g in order[m:])}: no time left ({1e3 * left:.0f} ms left, "
                             f"iteration ~{1e3 * iter_s:.0f} ms, check ~{1e3 * check_s:.0f} ms)")
                break
            # an equal share of what is left, but at least a candidate's minimum (guide QP, one iteration, check):
            # those that do not fit come first on the next tick
            cand_deadline = t_c + min(cfg.escape_budget_s, max(left / (n - m), iter_s + check_s))
            n_tried += 1
            it = self._cold_iterate(s0, geom, keys)
            ok, _ = self.state_update(it, geom, s0, guide, stats, with_collision=False)
            if not ok:
                tried.append(f"{label}: guide QP failed")
                continue
            status, k, _, _, failure = self._admm(it, geom, s0, s_ref, stats, cand_deadline, cfg.escape_iterations)
            if failure:
                tried.append(f"{label}: {failure}")
                continue
            inputs = it.inputs.detach().cpu().numpy()
            states = rollout_np(self.model, s0_np, inputs)
            rep = self._check(states, geom)
            cost = self.tracking_cost(states, inputs, s_ref)
            tried.append(f"{label} ({k} it): cost {cost:.1f} {'safe' if rep.safe else 'unsafe'}")
            if rep.safe and cost < best_cost:
                best_cost = cost
                best = (it, states, inputs, rep, status, k, label)
        self._escape_next = start + n_tried
        self._escape_pending = n_tried < n and best is None
        own = "unsafe/failed" if not math.isfinite(own_cost) else f"{own_cost:.1f}"
        summary = f"; escape around {chosen[j].name or j} (own plan cost {own}): " + ", ".join(tried)
        if best is None:
            logger.info("scale_admm: no escape candidate accepted%s", summary)
            return None
        it, states, inputs, rep, status, k, label = best
        self._escape_next = 0
        logger.info("scale_admm: escape candidate %s accepted%s", label, summary)
        return it, states, inputs, rep, status, k, f"{summary}; took {label}"


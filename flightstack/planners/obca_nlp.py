"""The OBCA NLP (casadi + IPOPT) for :mod:`flightstack.planners.obca`: one NLP per obstacle signature.

A signature is the tuple of the selected obstacles' exact face counts (the optimizer sorts them, so few are built
per flight): no duplicated faces, no dummy obstacles. Variables, per obstacle j (face count F_j), part i (n_i
faces) and constraint slot t = 0..T-1: ``lam (T, N, F_j) >= 0``, ``mu_i (T, E, n_i) >= 0`` and, when softened,
``slack (T, N) >= 0``. ``samples`` mode: slot t certifies the pose at step t+1 (E = 1), as the original. ``swept``
mode (our addition): slot t certifies the poses at steps t and t+1 with the SAME obstacle dual ``lam`` (E = 2, own
``mu`` per end, step 0 is the measured state), so one hyperplane separates the obstacle from the convex hull of both
placements, i.e. the whole step's linear sweep. Every block keeps its time axis first, so a warm start is a shift
along axis 0 (:func:`remap`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flightstack.geometry import Polytope
from flightstack.models import QuadrotorModel

logger = logging.getLogger(__name__)

__all__ = ["ORIGINAL_IPOPT", "NLPSpec", "OBCANLP", "build_nlp", "remap"]

#: IPOPT settings of the original (XiaojingGeorgeZhang/OBCA@bc9d799, AutonomousParking/ParkingSignedDist.jl:41-43,
#: the same in ParkingDist.jl:41-43); ``max_iter`` and ``tol`` are config fields (same file and line).
ORIGINAL_IPOPT: dict[str, Any] = {
    "hessian_approximation": "exact",
    "mumps_pivtol": 1e-6,
    "alpha_for_y": "min",
    "recalc_y": "yes",
    "mumps_mem_percent": 6000,
    "min_hessian_perturbation": 1e-12,
    "jacobian_regularization_value": 1e-7,
}


@dataclass(frozen=True)
class NLPSpec:
    """What fixes the NLP's structure: per obstacle face counts, the margin mode and the formulation."""

    faces: tuple[int, ...]
    swept: bool
    soft: bool
    norm_equal: bool
    warm: bool  # IPOPT warm_start_init_point (multipliers given)


@dataclass
class OBCANLP:
    """A built NLP: the casadi solver, index arrays (``x_idx`` / ``g_idx``: "S" (T, 9), "U" (T, 4), "dyn" (T, 9);
    per obstacle j ``obs_x[j]`` / ``obs_g[j]`` dicts of arrays, time first), bounds and the build time."""

    spec: NLPSpec
    solver: Any
    n_x: int
    n_g: int
    x_idx: dict[str, np.ndarray]
    g_idx: dict[str, np.ndarray]
    obs_x: list[dict[str, np.ndarray]]
    obs_g: list[dict[str, np.ndarray]]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    build_s: float
    stop: Any = None  # the iteration callback (kept alive while the solver lives)
    meta: dict[str, Any] = field(default_factory=dict)


class _Counter:
    def __init__(self) -> None:
        self.n = 0

    def take(self, shape: tuple[int, ...]) -> np.ndarray:
        """Indices of the next block, laid out as casadi's column-major vec of a (shape[-1], prod(rest)) matrix."""
        k = int(np.prod(shape))
        idx = self.n + np.arange(k).reshape(shape)
        self.n += k
        return idx


def _stop_callback(n_x: int, n_g: int, should_stop: Callable[[], bool]) -> Any:
    """An IPOPT iteration callback that asks IPOPT to stop (User_Requested_Stop, last iterate kept) when
    ``should_stop()``."""
    import casadi as ca

    class _Stop(ca.Callback):
        def __init__(self) -> None:
            ca.Callback.__init__(self)
            self.construct("obca_stop", {})

        def get_n_in(self) -> int:
            return ca.nlpsol_n_out()

        def get_n_out(self) -> int:
            return 1

        def get_name_in(self, i: int) -> str:
            return ca.nlpsol_out(i)

        def get_name_out(self, i: int) -> str:
            return "ret"

        def get_sparsity_in(self, i: int) -> Any:
            name = ca.nlpsol_out(i)
            if name == "f":
                return ca.Sparsity.scalar()
            if name in ("x", "lam_x"):
                return ca.Sparsity.dense(n_x)
            if name in ("g", "lam_g"):
                return ca.Sparsity.dense(n_g)
            return ca.Sparsity(0, 0)

        def eval(self, arg: list[Any]) -> list[Any]:
            return [1 if should_stop() else 0]

    return _Stop()


def build_nlp(
    spec: NLPSpec,
    model: QuadrotorModel,
    parts: list[Polytope],
    weights: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    horizon: int,
    d_min_m: float,
    slack_penalty: tuple[float, float],
    state_bounds: bool,
    ipopt: dict[str, Any],
    should_stop: Callable[[], bool] | None = None,
    jit: bool = False,
) -> OBCANLP:
    """Build the NLP of ``spec``. ``weights = (Q_s, Q_u, Q_terminal, u_hover)``; parameters ``p = [s0 (9), s_ref
    steps 1..T (9T, step-major), then per obstacle A_j (F_j x 3 row-major) and b_j (F_j)]``."""
    import casadi as ca

    from flightstack.models.quadrotor_casadi import casadi_functions

    t0 = time.perf_counter()
    Q_s, Q_u, Q_t, u_hover = weights
    T, N = horizon, len(parts)
    E = 2 if spec.swept else 1
    fns = casadi_functions(model)
    step, rot = fns["step"], fns["rotation"]
    xc, gc = _Counter(), _Counter()
    S = ca.SX.sym("S", 9, T)
    U = ca.SX.sym("U", 4, T)
    x_idx = {"S": xc.take((T, 9)), "U": xc.take((T, 4))}
    s0 = ca.SX.sym("s0", 9)
    sref = ca.SX.sym("sref", 9, T)
    params: list[Any] = [s0, ca.vec(sref)]
    xs: list[Any] = [ca.vec(S), ca.vec(U)]
    gs: list[Any] = []
    lbg: list[np.ndarray] = []
    ubg: list[np.ndarray] = []
    lbx_obs: list[np.ndarray] = []
    # dynamics and the tracking cost
    prev = s0
    dyn = []
    cost = 0
    for t in range(T):
        dyn.append(S[:, t] - step(prev, U[:, t]))
        W = Q_t if t == T - 1 else Q_s
        cost += ca.sumsqr(ca.DM(np.sqrt(W)) * (S[:, t] - sref[:, t]))
        cost += ca.sumsqr(ca.DM(np.sqrt(Q_u)) * (U[:, t] - ca.DM(u_hover)))
        prev = S[:, t]
    gs.append(ca.vertcat(*dyn))
    g_idx = {"dyn": gc.take((T, 9))}
    lbg.append(np.zeros(9 * T))
    ubg.append(np.zeros(9 * T))
    # poses 0..T (0 = the measured state) and the rotation rows per slot end
    R_all = [rot(s0)] + [rot(S[:, t]) for t in range(T)]
    P_all = ca.horzcat(s0[0:3], S[0:3, :])
    ends = [list(range(0, T)), list(range(1, T + 1))] if spec.swept else [list(range(1, T + 1))]
    P_end = [P_all[:, e] for e in ends]
    R_rows = [[[ca.horzcat(*[R_all[p][r, c] for p in e]) for c in range(3)] for r in range(3)] for e in ends]
    obs_x: list[dict[str, np.ndarray]] = []
    obs_g: list[dict[str, np.ndarray]] = []
    lin, quad = slack_penalty
    for j, F in enumerate(spec.faces):
        Ap = ca.SX.sym(f"A{j}", 3 * F)
        bp = ca.SX.sym(f"b{j}", F)
        params += [Ap, bp]
        At = ca.reshape(Ap, 3, F)  # columns = rows of A_j
        A = At.T
        Bm = ca.repmat(bp, 1, T)
        ox: dict[str, np.ndarray] = {"lam": np.empty((T, N, F), dtype=int)}
        og: dict[str, np.ndarray] = {
            "dist": np.empty((T, N, E), dtype=int),
            "eq": np.empty((T, N, E, 3), dtype=int),
            "norm": np.empty((T, N), dtype=int),
        }
        for i, part in enumerate(parts):
            n_i = part.n_faces
            G, h = np.asarray(part.A), np.asarray(part.b)
            lam = ca.SX.sym(f"l{j}_{i}", F, T)
            xs.append(ca.vec(lam))
            ox["lam"][:, i] = xc.take((T, F))
            lbx_obs.append(np.zeros(F * T))
            a = At @ lam  # (3, T)
            mus = []
            for e in range(E):
                mu = ca.SX.sym(f"m{j}_{i}_{e}", n_i, T)
                xs.append(ca.vec(mu))
                ox[f"mu{i}_{e}"] = xc.take((T, n_i))
                lbx_obs.append(np.zeros(n_i * T))
                mus.append(mu)
            sl = None
            if spec.soft:
                sl = ca.SX.sym(f"s{j}_{i}", 1, T)
                xs.append(ca.vec(sl))
                ox[f"sl{i}"] = xc.take((T,))
                lbx_obs.append(np.zeros(T))
                cost += lin * ca.sum2(sl) + quad * ca.sumsqr(sl)
            for e in range(E):
                mu = mus[e]
                dist = ca.sum1((A @ P_end[e] - Bm) * lam) - ca.DM(h).T @ mu
                if sl is not None:
                    dist = dist + sl
                gs.append(ca.vec(dist))
                og["dist"][:, i, e] = gc.take((T,))
                lbg.append(np.full(T, d_min_m))
                ubg.append(np.full(T, np.inf))
                Rr = R_rows[e]
                rta = ca.vertcat(*[Rr[0][c] * a[0, :] + Rr[1][c] * a[1, :] + Rr[2][c] * a[2, :] for c in range(3)])
                gs.append(ca.vec(ca.DM(G).T @ mu + rta))
                og["eq"][:, i, e] = gc.take((T, 3))
                lbg.append(np.zeros(3 * T))
                ubg.append(np.zeros(3 * T))
            gs.append(ca.vec(ca.sum1(a * a)))
            og["norm"][:, i] = gc.take((T,))
            lbg.append(np.ones(T) if spec.norm_equal else np.full(T, -np.inf))
            ubg.append(np.ones(T))
        obs_x.append(ox)
        obs_g.append(og)
    X = ca.vertcat(*xs)
    g = ca.vertcat(*gs)
    n_x, n_g = xc.n, gc.n
    assert X.shape[0] == n_x and g.shape[0] == n_g
    s_min, s_max = model.state_bounds()
    u_min, u_max = model.input_bounds()
    if not state_bounds:
        s_min, s_max = np.full(9, -np.inf), np.full(9, np.inf)
    lbx = np.concatenate([np.tile(s_min, T), np.tile(u_min, T)] + lbx_obs)
    ubx = np.concatenate([np.tile(s_max, T), np.tile(u_max, T), np.full(n_x - 13 * T, np.inf)])
    opts: dict[str, Any] = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", **ipopt}}
    stop = None
    if should_stop is not None:
        stop = _stop_callback(n_x, n_g, should_stop)
        opts["iteration_callback"] = stop
    if jit:
        opts.update({"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"], "verbose": False}})
    name = f"obca_{'w' if spec.warm else 'c'}_{len(spec.faces)}_{abs(hash(spec)) % 10**8}"
    solver = ca.nlpsol(name, "ipopt", {"x": X, "p": ca.vertcat(*params), "f": cost, "g": g}, opts)
    built = OBCANLP(
        spec=spec,
        solver=solver,
        n_x=n_x,
        n_g=n_g,
        x_idx=x_idx,
        g_idx=g_idx,
        obs_x=obs_x,
        obs_g=obs_g,
        lbx=lbx,
        ubx=ubx,
        lbg=np.concatenate(lbg),
        ubg=np.concatenate(ubg),
        build_s=time.perf_counter() - t0,
        stop=stop,
    )
    logger.info(
        "obca: built NLP faces=%s swept=%s soft=%s warm=%s (%d variables, %d constraints) in %.2f s",
        spec.faces,
        spec.swept,
        spec.soft,
        spec.warm,
        n_x,
        n_g,
        built.build_s,
    )
    return built


def remap(
    new_idx: dict[str, np.ndarray], old_idx: dict[str, np.ndarray], old: np.ndarray, out: np.ndarray, shift: int
) -> None:
    """Copy the blocks of ``old`` (laid out by ``old_idx``) into ``out`` (laid out by ``new_idx``) shifted by
    ``shift`` steps along the time axis (the tail repeats the last slot); blocks of another shape are skipped."""
    for key, idx in new_idx.items():
        src = old_idx.get(key)
        if src is None or src.shape != idx.shape:
            continue
        T = idx.shape[0]
        tt = np.minimum(np.arange(T) + shift, T - 1)
        out[idx] = old[src[tt]]

"""Random (and deliberately degenerate) dual-update QP instances from raw numpy geometry.

For tests and ``tools/bench_dual_update.py``; independent of :mod:`flightstack.geometry`. Everything is
float64 numpy; :func:`random_dual_batch` turns it into a :class:`DualQPBatch` on a chosen device/dtype.
"""

from __future__ import annotations

import numpy as np
import torch

from flightstack.collision.dual_qp import DualQPBatch, build_dual_qp

__all__ = ["random_rotation", "box_hrep", "prism_hrep", "random_scene", "random_dual_batch"]


def random_rotation(rng: np.random.Generator, axis_aligned: bool = False) -> np.ndarray:
    """Uniform random rotation (3, 3); with ``axis_aligned`` a random signed permutation (det +1)."""
    if axis_aligned:
        P = np.eye(3)[rng.permutation(3)] * rng.choice([-1.0, 1.0], size=3)[:, None]
        if np.linalg.det(P) < 0:
            P[0] *= -1
        return P
    Q, Rr = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(Rr))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def box_hrep(half: np.ndarray, R: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box ``{c + R u : |u| <= half}`` as ``(A (6,3), b (6,))``, unit rows."""
    A = np.vstack([R.T, -R.T])
    b = np.concatenate([half, half]) + A @ c
    return A, b


def prism_hrep(k: int, radius: float, z0: float, z1: float, c_xy: np.ndarray, rot: float):
    """Vertical prism over a regular k-gon: ``(A (k+2, 3), b (k+2,))``."""
    ang = rot + 2 * np.pi * np.arange(k) / k
    N = np.stack([np.cos(ang), np.sin(ang), np.zeros(k)], 1)
    c = np.array([c_xy[0], c_xy[1], 0.0])
    b = radius * np.cos(np.pi / k) + N @ c
    A = np.vstack([N, [0, 0, 1.0], [0, 0, -1.0]])
    return A, np.concatenate([b, [z1, -z0]])


def _pad(A: np.ndarray, b: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    if A.shape[0] > m:
        raise ValueError(f"polytope has {A.shape[0]} faces > pad size {m}")
    rep = m - A.shape[0]
    return np.vstack([A, np.repeat(A[-1:], rep, 0)]), np.concatenate([b, np.repeat(b[-1:], rep)])


def random_scene(rng: np.random.Generator, N: int, M: int, T: int, *, no: int = 6,
                 degenerate: float = 0.5, zeta_scale: float | None = None) -> dict:
    """A random scene in numpy: parts (boxes about their centres), obstacles (boxes / prisms, padded to
    ``no`` faces), a body trajectory and ADMM multipliers.

    ``degenerate`` is the share of degenerate choices: axis-aligned rotations, identical/parallel faces,
    touching or deeply penetrating placements, far obstacles, zero multipliers.
    Returns dict with A (N,6,3), b (N,6), C (M,no,3), d (M,no), R (T,3,3), rho (T,N,3), zeta (N,M,T),
    xi (N,M,T,3).
    """
    deg = lambda: rng.random() < degenerate  # noqa: E731
    A = np.zeros((N, 6, 3))
    b = np.zeros((N, 6))
    centres = np.zeros((N, 3))
    for i in range(N):
        half = rng.uniform(0.03, 0.3, 3) if not deg() else np.full(3, rng.choice([0.05, 0.1, 0.2]))
        Rp = random_rotation(rng, axis_aligned=deg())
        A[i], b[i] = box_hrep(half, Rp, np.zeros(3))
        centres[i] = 0.0 if i == 0 else rng.normal(scale=0.2, size=3)
    C = np.zeros((M, no, 3))
    d = np.zeros((M, no))
    obs_c = np.zeros((M, 3))
    for j in range(M):
        kind = rng.integers(3)
        c = rng.normal(scale=2.0, size=3)
        if kind == 2 and no >= 5:
            k = int(rng.integers(3, no - 1))
            Aj, dj = prism_hrep(k, rng.uniform(0.2, 2.0), c[2] - rng.uniform(0.2, 2), c[2] + rng.uniform(0.2, 2),
                                c[:2], rng.uniform(0, 2 * np.pi) if not deg() else 0.0)
        else:
            Aj, dj = box_hrep(rng.uniform(0.1, 2.0, 3), random_rotation(rng, axis_aligned=deg()), c)
        C[j], d[j] = _pad(Aj, dj, no)
        obs_c[j] = c
    R = np.stack([random_rotation(rng, axis_aligned=deg()) for _ in range(T)])
    p = np.zeros((T, 3))
    for t in range(T):
        mode = rng.integers(5)
        base = obs_c[rng.integers(M)]
        if mode == 0:  # deep inside an obstacle
            p[t] = base + rng.normal(scale=0.05, size=3)
        elif mode == 1:  # far away
            p[t] = base + rng.normal(size=3) / 0.1 * rng.choice([1.0, 10.0])
        elif mode == 2 and deg():  # exactly at a face offset (touching / coplanar faces)
            j = int(rng.integers(M))
            f = int(rng.integers(no))
            p[t] = obs_c[j] + C[j, f] * (d[j, f] - C[j, f] @ obs_c[j] + b[0, 0])
        else:
            p[t] = base + rng.normal(scale=2.0, size=3)
    rho = p[:, None, :] + np.einsum("tfg,ng->tnf", R, centres)
    zs = zeta_scale
    if zs is None:
        zs = 0.0 if deg() else float(rng.choice([0.1, 1.0, 3.0]))
    zeta = rng.normal(scale=zs, size=(N, M, T)) if zs > 0 else np.zeros((N, M, T))
    xi = rng.normal(scale=zs, size=(N, M, T, 3)) if zs > 0 else np.zeros((N, M, T, 3))
    if deg() and zs > 0:
        zeta[rng.random((N, M, T)) < 0.3] = 0.0
        xi[rng.random((N, M, T)) < 0.3] = 0.0
    return dict(A=A, b=b, C=C, d=d, R=R, rho=rho, zeta=zeta, xi=xi)


def scene_to_batch(scene: dict, dtype=torch.float64, device="cpu") -> DualQPBatch:
    t = {k: torch.as_tensor(v, dtype=dtype, device=device) for k, v in scene.items()}
    return build_dual_qp(t["A"], t["b"], t["C"], t["d"], t["R"], t["rho"], t["zeta"], t["xi"])


def random_dual_batch(seed: int, N: int, M: int, T: int, *, dtype=torch.float64, device="cpu",
                      **kw) -> tuple[DualQPBatch, dict]:
    """``(batch, scene)`` for a random scene (see :func:`random_scene`)."""
    scene = random_scene(np.random.default_rng(seed), N, M, T, **kw)
    return scene_to_batch(scene, dtype, device), scene

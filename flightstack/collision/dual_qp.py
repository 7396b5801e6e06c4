"""Data of the ADMM dual-update QPs (paper section IV-B/C) for a whole horizon, batched in torch.

For robot part i (``A_i x <= b_i`` relative to its scale centre, ``b_i > 0``), obstacle j
(``C_j y <= d_j`` in the world) and step t (body rotation ``R_t``, part centre ``rho_ti``), the
dual-update QP in ``y = (lambda (nr), mu (no), gamma (1)) >= 0`` is::

    minimize 1/2 || K^T y + bb ||^2   s.t.  kappa^T y = eta (= 1)

    K     = [[0,              A_i      ],     (nr, 4)  rows of lambda
             [d_j - C_j rho,  C_j R_t  ],     (no, 4)  rows of mu
             [1,              0        ]]     (1, 4)   row of gamma
    bb    = (1 + zeta_ijt, xi_ijt)            (4,)
    kappa = (b_i, 0, 0)                       (n,)     n = nr + no + 1

and ``K^T y + bb = (T_ijt + zeta_ijt, R_ijt + xi_ijt)`` with the paper's residuals
``T = (d_j - C_j rho)^T mu + gamma + 1`` and ``R = A_i^T lambda + R_t^T C_j^T mu``
(see :func:`constraint_residuals`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["DualQPBatch", "build_dual_qp", "constraint_residuals"]


@dataclass
class DualQPBatch:
    """A batch of ``B = N*M*T`` dual-update QPs, flattened row-major over (i, j, t).

    Attributes:
        K: (B, n, 4) constraint-map matrix (rows lambda, mu, gamma).
        bb: (B, 4) offset ``(1 + zeta, xi)``.
        kappa: (B, n) equality normal ``(b_i, 0, 0)``.
        eta: right-hand side of the equality (always 1).
        nr, no: faces of the robot part / obstacle (padded counts).
        shape: (N, M, T).
    """

    K: torch.Tensor
    bb: torch.Tensor
    kappa: torch.Tensor
    nr: int
    no: int
    shape: tuple[int, int, int]
    eta: float = 1.0

    @property
    def B(self) -> int:
        return int(self.K.shape[0])

    @property
    def n(self) -> int:
        return self.nr + self.no + 1

    def objective(self, y: torch.Tensor) -> torch.Tensor:
        """``1/2 ||K^T y + bb||^2`` for ``y (B, n)`` -> (B,)."""
        r = torch.einsum("bnk,bn->bk", self.K, y) + self.bb
        return 0.5 * (r * r).sum(-1)


def _check(name: str, t: torch.Tensor, shape: tuple) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and t.shape[k] != s for k, s in enumerate(shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(t.shape)}")


def _validate(A, b, C, d, R, rho) -> tuple[int, int, int, int, int]:
    _check("A", A, (None, None, 3))
    N, nr = int(A.shape[0]), int(A.shape[1])
    _check("b", b, (N, nr))
    _check("C", C, (None, None, 3))
    M, no = int(C.shape[0]), int(C.shape[1])
    _check("R", R, (None, 3, 3))
    T = int(R.shape[0])
    if isinstance(d, torch.Tensor) and d.dim() == 3:
        _check("d", d, (T, M, no))
    else:
        _check("d", d, (M, no))
    _check("rho", rho, (T, N, 3))
    return N, nr, M, no, T


def _d_nmto(d: torch.Tensor) -> torch.Tensor:
    """Obstacle offsets broadcastable to (N, M, T, no): static ``(M, no)`` or per step ``(T, M, no)``."""
    if d.dim() == 3:
        return d.permute(1, 0, 2)[None]
    return d[None, :, None, :]


def build_dual_qp(
    A: torch.Tensor,
    b: torch.Tensor,
    C: torch.Tensor,
    d: torch.Tensor,
    R: torch.Tensor,
    rho: torch.Tensor,
    zeta: torch.Tensor,
    xi: torch.Tensor,
) -> DualQPBatch:
    """Build the ``N*M*T`` dual-update QPs.

    Args:
        A: (N, nr, 3) robot-part face normals (body frame), relative to the part centres.
        b: (N, nr) robot-part offsets, ``b > 0`` (centre strictly inside).
        C: (M, no, 3) obstacle face normals (world), d: (M, no) offsets, or (T, M, no) per step for moving
            obstacles (``d_j(t) = d_j + C_j tau_j(t)`` for a translation ``tau_j(t)``).
        R: (T, 3, 3) body-to-world rotations, rho: (T, N, 3) part centres in the world.
        zeta: (N, M, T) and xi: (N, M, T, 3) scaled ADMM multipliers.

    Returns:
        DualQPBatch on the device/dtype of ``A`` (all inputs must agree).

    Raises:
        ValueError on inconsistent shapes or ``b <= 0``; TypeError on non-tensors.
    """
    N, nr, M, no, T = _validate(A, b, C, d, R, rho)
    _check("zeta", zeta, (N, M, T))
    _check("xi", xi, (N, M, T, 3))
    if bool((b <= 0).any()):
        raise ValueError(f"b: robot-part offsets must be > 0 (centre strictly inside), min is {float(b.min())}")
    dt, dev = A.dtype, A.device
    C, d, R, rho, zeta, xi, b = (x.to(dtype=dt, device=dev) for x in (C, d, R, rho, zeta, xi, b))
    n = nr + no + 1
    B = N * M * T
    K = torch.zeros((N, M, T, n, 4), dtype=dt, device=dev)
    K[:, :, :, :nr, 1:] = A[:, None, None, :, :]
    # mu rows: d_j - C_j rho_ti  and  C_j R_t
    Crho = torch.einsum("mof,tnf->nmto", C, rho)  # (N, M, T, no)
    K[:, :, :, nr : nr + no, 0] = _d_nmto(d) - Crho
    CR = torch.einsum("mof,tfg->mtog", C, R)  # (M, T, no, 3)
    K[:, :, :, nr : nr + no, 1:] = CR[None]
    K[:, :, :, nr + no, 0] = 1.0
    bb = torch.cat([(1.0 + zeta)[..., None], xi], dim=-1).reshape(B, 4)
    kappa = torch.zeros((N, M, T, n), dtype=dt, device=dev)
    kappa[:, :, :, :nr] = b[:, None, None, :]
    return DualQPBatch(K=K.reshape(B, n, 4), bb=bb, kappa=kappa.reshape(B, n), nr=nr, no=no, shape=(N, M, T))


def constraint_residuals(
    lam: torch.Tensor,
    mu: torch.Tensor,
    gamma: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    C: torch.Tensor,
    d: torch.Tensor,
    R: torch.Tensor,
    rho: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's collision residuals.

    ``T_res[i,j,t] = (d_j - C_j rho_ti)^T mu + gamma + 1`` (N, M, T) and
    ``R_res[i,j,t] = A_i^T lambda + R_t^T C_j^T mu`` (N, M, T, 3), for ``lam (N,M,T,nr)``,
    ``mu (N,M,T,no)``, ``gamma (N,M,T)`` and the geometry of :func:`build_dual_qp` (``d`` (M, no) or
    (T, M, no)).
    """
    N, nr, M, no, T = _validate(A, b, C, d, R, rho)
    _check("lam", lam, (N, M, T, nr))
    _check("mu", mu, (N, M, T, no))
    _check("gamma", gamma, (N, M, T))
    gap = _d_nmto(d) - torch.einsum("mof,tnf->nmto", C, rho)  # (N, M, T, no)
    T_res = (gap * mu).sum(-1) + gamma + 1.0
    R_res = torch.einsum("nrf,nmtr->nmtf", A, lam) + torch.einsum("mof,tfg,nmto->nmtg", C, R, mu)
    return T_res, R_res

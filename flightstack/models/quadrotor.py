"""Quadrotor prediction model for the MPC (paper section IV-A, ``s_{t+1} = s_t + f(s_t, u_t)``).

State ``s = (p_enu (3) m, v_enu (3) m/s, roll, pitch, yaw rad)`` (9), attitude as ZYX Euler angles of the FLU
body in the ENU world (``R = Rz(yaw) Ry(pitch) Rx(roll)``). Input ``u = (roll_cmd rad, pitch_cmd rad,
yaw_rate_cmd rad/s, thrust_acc m/s^2)`` (4), thrust as a mass-normalised acceleration along body z.
Layouts match :mod:`flightstack.planners.base`.

Continuous dynamics::

    p'     = v
    v'     = R(roll, pitch, yaw) e3 * thrust_acc - g e3 - k_drag v
    roll'  = (roll_cmd - roll) / tau          (first-order attitude response)
    pitch' = (pitch_cmd - pitch) / tau
    yaw'   = yaw_rate_cmd

discretised with ``substeps`` classical RK4 steps over ``dt_s`` (zero-order hold on ``u``). Everything is torch,
batched over leading dimensions, with dtype/device taken from the inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = ["QuadrotorLimits", "QuadrotorModel", "STATE_DIM", "INPUT_DIM", "GRAVITY_MPS2"]

STATE_DIM = 9
INPUT_DIM = 4
GRAVITY_MPS2 = 9.80665
_IDX_ANG = slice(6, 9)


@dataclass(frozen=True)
class QuadrotorLimits:
    """Box limits of the prediction model (per axis; inf = unbounded)."""

    max_tilt_rad: float = math.radians(35.0)  # |roll|, |pitch| and their commands
    thrust_acc_min_mps2: float = 0.3 * GRAVITY_MPS2
    thrust_acc_max_mps2: float = 2.0 * GRAVITY_MPS2
    max_speed_xy_mps: float = 6.0  # |v_east|, |v_north|
    max_speed_z_mps: float = 3.0  # |v_up|
    max_yaw_rate_radps: float = math.radians(90.0)

    def __post_init__(self) -> None:
        for name in ("max_tilt_rad", "max_speed_xy_mps", "max_speed_z_mps", "max_yaw_rate_radps"):
            v = getattr(self, name)
            if not (v > 0):  # also rejects NaN
                raise ValueError(f"QuadrotorLimits.{name}: {v!r}, expected > 0")
        if not (0 <= self.thrust_acc_min_mps2 < self.thrust_acc_max_mps2):
            raise ValueError(
                f"QuadrotorLimits.thrust_acc_min_mps2/max: ({self.thrust_acc_min_mps2!r}, "
                f"{self.thrust_acc_max_mps2!r}), expected 0 <= min < max"
            )
        if self.max_tilt_rad >= math.pi / 2:
            raise ValueError(f"QuadrotorLimits.max_tilt_rad: {self.max_tilt_rad!r}, expected < pi/2")


def _check_last(name: str, x: torch.Tensor, n: int) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() < 1 or x.shape[-1] != n:
        raise ValueError(f"{name}: expected shape (..., {n}), got {tuple(x.shape)}")


@dataclass(frozen=True)
class QuadrotorModel:
    """Discrete quadrotor model ``s_{t+1} = step(s_t, u_t)`` (see the module docstring).

    Attributes:
        dt_s: step length (s).
        tau_att_s: time constant of the roll/pitch response (s).
        drag_per_s: linear drag coefficient ``k_drag`` (1/s), acceleration ``-k_drag v``.
        gravity_mps2: gravity.
        limits: box limits (:class:`QuadrotorLimits`).
        substeps: RK4 sub-steps per ``dt_s``.
    """

    dt_s: float = 0.1
    tau_att_s: float = 0.15
    drag_per_s: float = 0.1
    gravity_mps2: float = GRAVITY_MPS2
    limits: QuadrotorLimits = field(default_factory=QuadrotorLimits)
    substeps: int = 1

    n_s = STATE_DIM
    n_u = INPUT_DIM

    def __post_init__(self) -> None:
        for name in ("dt_s", "tau_att_s", "gravity_mps2"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"QuadrotorModel.{name}: {v!r}, expected a finite value > 0")
        if not (self.drag_per_s >= 0 and math.isfinite(self.drag_per_s)):
            raise ValueError(f"QuadrotorModel.drag_per_s: {self.drag_per_s!r}, expected a finite value >= 0")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"QuadrotorModel.substeps: {self.substeps!r}, expected an int >= 1")

    # ------------------------------------------------------------------ bounds and equilibria
    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(s_min (9,), s_max (9,))`` float64; inf where unbounded (position, yaw)."""
        lim = self.limits
        inf = math.inf
        vxy, vz, tilt = lim.max_speed_xy_mps, lim.max_speed_z_mps, lim.max_tilt_rad
        s_max = np.array([inf, inf, inf, vxy, vxy, vz, tilt, tilt, inf])
        return -s_max, s_max

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(u_min (4,), u_max (4,))`` float64."""
        lim = self.limits
        u_min = np.array([-lim.max_tilt_rad, -lim.max_tilt_rad, -lim.max_yaw_rate_radps, lim.thrust_acc_min_mps2])
        u_max = np.array([lim.max_tilt_rad, lim.max_tilt_rad, lim.max_yaw_rate_radps, lim.thrust_acc_max_mps2])
        return u_min, u_max

    @property
    def s_min(self) -> np.ndarray:
        return self.state_bounds()[0]

    @property
    def s_max(self) -> np.ndarray:
        return self.state_bounds()[1]

    @property
    def u_min(self) -> np.ndarray:
        return self.input_bounds()[0]

    @property
    def u_max(self) -> np.ndarray:
        return self.input_bounds()[1]

    def hover_input(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
        """The hover input ``(0, 0, 0, g)`` (4,): with zero velocity and level attitude an equilibrium."""
        return torch.tensor([0.0, 0.0, 0.0, self.gravity_mps2], dtype=dtype, device=device)

    def hover_state(
        self,
        pos_enu_m=(0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """A hover state (9,) at ``pos_enu_m`` with heading ``yaw_rad``."""
        p = [float(x) for x in pos_enu_m]
        if len(p) != 3:
            raise ValueError(f"hover_state.pos_enu_m: expected 3 entries, got {len(p)}")
        return torch.tensor(p + [0.0, 0.0, 0.0, 0.0, 0.0, float(yaw_rad)], dtype=dtype, device=device)

    # ------------------------------------------------------------------ attitude
    @staticmethod
    def _trig(s: torch.Tensor):
        ang = s[..., _IDX_ANG]
        c, sn = torch.cos(ang), torch.sin(ang)
        return c[..., 0], sn[..., 0], c[..., 1], sn[..., 1], c[..., 2], sn[..., 2]

    def rotation(self, s: torch.Tensor) -> torch.Tensor:
        """Body FLU -> world ENU rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)`` for ``s (..., 9)`` -> (..., 3, 3)."""
        _check_last("s", s, STATE_DIM)
        cr, sr, cp, sp, cy, sy = self._trig(s)
        row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
        row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
        row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
        return torch.stack([row0, row1, row2], -2)

    def rotation_jacobian(self, s: torch.Tensor) -> torch.Tensor:
        """``dR/ds`` for ``s (..., 9)`` -> (..., 3, 3, 9); only the last three (roll, pitch, yaw) slices are nonzero."""
        _check_last("s", s, STATE_DIM)
        cr, sr, cp, sp, cy, sy = self._trig(s)
        z = torch.zeros_like(cr)
        # dR/droll
        d_r = torch.stack(
            [
                torch.stack([z, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr], -1),
                torch.stack([z, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr], -1),
                torch.stack([z, cp * cr, -cp * sr], -1),
            ],
            -2,
        )
        # dR/dpitch
        d_p = torch.stack(
            [
                torch.stack([-cy * sp, cy * cp * sr, cy * cp * cr], -1),
                torch.stack([-sy * sp, sy * cp * sr, sy * cp * cr], -1),
                torch.stack([-cp, -sp * sr, -sp * cr], -1),
            ],
            -2,
        )
        # dR/dyaw
        d_y = torch.stack(
            [
                torch.stack([-sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr], -1),
                torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
                torch.stack([z, z, z], -1),
            ],
            -2,
        )
        J = torch.zeros(s.shape[:-1] + (3, 3, STATE_DIM), dtype=s.dtype, device=s.device)
        J[..., 6] = d_r
        J[..., 7] = d_p
        J[..., 8] = d_y
        return J

    def part_centers(self, s: torch.Tensor, c_parts: torch.Tensor) -> torch.Tensor:
        """World positions ``rho_i = p + R c_i`` of body-frame points ``c_parts (N, 3)`` for ``s (..., 9)``.

        Returns (..., N, 3).
        """
        _check_last("s", s, STATE_DIM)
        c = torch.as_tensor(c_parts, dtype=s.dtype, device=s.device)
        if c.dim() != 2 or c.shape[-1] != 3:
            raise ValueError(f"c_parts: expected shape (N, 3), got {tuple(c.shape)}")
        R = self.rotation(s)
        return s[..., None, 0:3] + torch.einsum("...ab,nb->...na", R, c)

    def part_centers_jacobian(self, s: torch.Tensor, c_parts: torch.Tensor) -> torch.Tensor:
        """``d rho_i / ds`` for ``s (..., 9)``, ``c_parts (N, 3)`` -> (..., N, 3, 9)."""
        _check_last("s", s, STATE_DIM)
        c = torch.as_tensor(c_parts, dtype=s.dtype, device=s.device)
        if c.dim() != 2 or c.shape[-1] != 3:
            raise ValueError(f"c_parts: expected shape (N, 3), got {tuple(c.shape)}")
        dR = self.rotation_jacobian(s)  # (..., 3, 3, 9)
        J = torch.einsum("...abk,nb->...nak", dR, c)
        eye = torch.eye(3, dtype=s.dtype, device=s.device)
        J[..., 0:3] = J[..., 0:3] + eye
        return J

    # ------------------------------------------------------------------ dynamics
    def _thrust_dir(self, s: torch.Tensor) -> torch.Tensor:
        """``R e3`` (..., 3)."""
        cr, sr, cp, sp, cy, sy = self._trig(s)
        return torch.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], -1)

    def continuous_dynamics(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f_c(s, u) = ds/dt`` for ``s (..., 9)``, ``u (..., 4)`` (broadcast) -> (..., 9)."""
        _check_last("s", s, STATE_DIM)
        _check_last("u", u, INPUT_DIM)
        batch = torch.broadcast_shapes(s.shape[:-1], u.shape[:-1])
        s = s.expand(batch + (STATE_DIM,))
        u = u.to(dtype=s.dtype).expand(batch + (INPUT_DIM,))
        v = s[..., 3:6]
        acc = self._thrust_dir(s) * u[..., 3:4] - self.drag_per_s * v
        acc = acc - torch.tensor([0.0, 0.0, self.gravity_mps2], dtype=s.dtype, device=s.device)
        inv_tau = 1.0 / self.tau_att_s
        att = torch.stack([(u[..., 0] - s[..., 6]) * inv_tau, (u[..., 1] - s[..., 7]) * inv_tau, u[..., 2]], -1)
        return torch.cat([v, acc, att], -1)

    def _stage(self, x: torch.Tensor, u: torch.Tensor, X: torch.Tensor, consts: tuple) -> tuple:
        """``f_c(x, u)`` and its directional derivative ``df_c/dx X + df_c/du E_u`` for a tangent ``X (..., 9, 13)``.

        Tangent columns 0..8 are d/ds, 9..12 d/du (``E_u`` selects them); exploits the sparsity of the Jacobian.
        """
        e_thrust, c_att, c_yaw = consts
        cr, sr, cp, sp, cy, sy = self._trig(x)
        a = u[..., 3]
        thrust_dir = torch.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], -1)
        # d(R e3)/d(roll, pitch, yaw) as columns, times the thrust
        G = (
            torch.stack(
                [
                    torch.stack([-cy * sp * sr + sy * cr, cy * cp * cr, -sy * sp * cr + cy * sr], -1),
                    torch.stack([-sy * sp * sr - cy * cr, sy * cp * cr, cy * sp * cr + sy * sr], -1),
                    torch.stack([-cp * sr, -sp * cr, torch.zeros_like(cr)], -1),
                ],
                -2,
            )
            * a[..., None, None]
        )
        v = x[..., 3:6]
        k = self.drag_per_s
        inv_tau = 1.0 / self.tau_att_s
        acc = thrust_dir * a[..., None] - k * v
        acc = acc - torch.tensor([0.0, 0.0, self.gravity_mps2], dtype=x.dtype, device=x.device)
        att = torch.stack([(u[..., 0] - x[..., 6]) * inv_tau, (u[..., 1] - x[..., 7]) * inv_tau, u[..., 2]], -1)
        f = torch.cat([v, acc, att], -1)
        Xv = X[..., 3:6, :]
        d_acc = G @ X[..., 6:9, :] - k * Xv + thrust_dir[..., :, None] * e_thrust
        d_att = c_att - inv_tau * X[..., 6:8, :]
        KX = torch.cat([Xv, d_acc, d_att, c_yaw.expand(X.shape[:-2] + (1, 13))], -2)
        return f, KX

    def step(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One discrete step ``s_{t+1} = s_t + f(s_t, u_t)`` (RK4, ``substeps`` per ``dt_s``).

        ``s (..., 9)``, ``u (..., 4)`` broadcast over leading dimensions -> (..., 9).
        """
        _check_last("s", s, STATE_DIM)
        _check_last("u", u, INPUT_DIM)
        h = self.dt_s / self.substeps
        x = s
        for _ in range(self.substeps):
            k1 = self.continuous_dynamics(x, u)
            k2 = self.continuous_dynamics(x + 0.5 * h * k1, u)
            k3 = self.continuous_dynamics(x + 0.5 * h * k2, u)
            k4 = self.continuous_dynamics(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def rollout(self, s0: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """States ``(..., T+1, 9)`` from ``s0 (..., 9)`` under ``inputs (..., T, 4)``."""
        _check_last("s0", s0, STATE_DIM)
        _check_last("inputs", inputs, INPUT_DIM)
        out = [s0]
        for t in range(inputs.shape[-2]):
            out.append(self.step(out[-1], inputs[..., t, :]))
        return torch.stack(out, -2)

    def _f_np(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`continuous_dynamics` for one state in plain numpy/math."""
        r, p, y = x[6], x[7], x[8]
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        a = u[3]
        k = self.drag_per_s
        inv_tau = 1.0 / self.tau_att_s
        return np.array([
            x[3], x[4], x[5],
            (cy * sp * cr + sy * sr) * a - k * x[3],
            (sy * sp * cr - cy * sr) * a - k * x[4],
            cp * cr * a - k * x[5] - self.gravity_mps2,
            (u[0] - x[6]) * inv_tau, (u[1] - x[7]) * inv_tau, u[2],
        ])

    def rollout_np(self, s0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """:meth:`rollout` for one trajectory in plain numpy (the same RK4 scheme; about 30x faster than the batched
        torch path for T ~ 16 on a CPU, where the planner's rollouts and safety checks use it). ``s0 (9,)``,
        ``inputs (T, 4)`` -> ``(T+1, 9)``. Tested equal to :meth:`rollout`."""
        U = np.asarray(inputs, dtype=float)
        out = np.empty((U.shape[0] + 1, STATE_DIM))
        out[0] = np.asarray(s0, dtype=float)
        h = self.dt_s / self.substeps
        for t in range(U.shape[0]):
            x = out[t]
            u = U[t]
            for _ in range(self.substeps):
                k1 = self._f_np(x, u)
                k2 = self._f_np(x + 0.5 * h * k1, u)
                k3 = self._f_np(x + 0.5 * h * k2, u)
                k4 = self._f_np(x + h * k3, u)
                x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            out[t + 1] = x
        return out

    def step_and_jacobians(self, s: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(step(s, u) (..., 9), d step/ds (..., 9, 9), d step/du (..., 9, 4))`` (exact RK4 derivatives)."""
        _check_last("s", s, STATE_DIM)
        _check_last("u", u, INPUT_DIM)
        batch = torch.broadcast_shapes(s.shape[:-1], u.shape[:-1])
        s = s.expand(batch + (STATE_DIM,))
        u = u.to(dtype=s.dtype).expand(batch + (INPUT_DIM,))
        h = self.dt_s / self.substeps
        dt, dev = s.dtype, s.device
        inv_tau = 1.0 / self.tau_att_s
        e_thrust = torch.zeros(13, dtype=dt, device=dev)
        e_thrust[12] = 1.0
        c_att = torch.zeros(2, 13, dtype=dt, device=dev)
        c_att[0, 9] = inv_tau
        c_att[1, 10] = inv_tau
        c_yaw = torch.zeros(1, 13, dtype=dt, device=dev)
        c_yaw[0, 11] = 1.0
        consts = (e_thrust, c_att, c_yaw)
        X0 = torch.zeros(9, 13, dtype=dt, device=dev)
        X0[:, :9] = torch.eye(9, dtype=dt, device=dev)
        x, X = s, X0.expand(batch + (9, 13))
        for _ in range(self.substeps):
            k1, K1 = self._stage(x, u, X, consts)
            k2, K2 = self._stage(x + 0.5 * h * k1, u, X + 0.5 * h * K1, consts)
            k3, K3 = self._stage(x + 0.5 * h * k2, u, X + 0.5 * h * K2, consts)
            k4, K4 = self._stage(x + h * k3, u, X + h * K3, consts)
            w = h / 6.0
            x = x + w * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            X = X + w * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
        return x, X[..., :9], X[..., 9:]

    def _stage_np(self, x: np.ndarray, u: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_stage` in numpy for ``x (T, 9)``, ``u (T, 4)``, ``X (T, 9, 13)``."""
        cr, sr = np.cos(x[:, 6]), np.sin(x[:, 6])
        cp, sp = np.cos(x[:, 7]), np.sin(x[:, 7])
        cy, sy = np.cos(x[:, 8]), np.sin(x[:, 8])
        a = u[:, 3]
        T = x.shape[0]
        td = np.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], -1)  # R e3 (T, 3)
        G = np.empty((T, 3, 3))  # d(R e3)/d(roll, pitch, yaw) as columns, times the thrust
        G[:, 0, 0] = -cy * sp * sr + sy * cr
        G[:, 0, 1] = cy * cp * cr
        G[:, 0, 2] = -sy * sp * cr + cy * sr
        G[:, 1, 0] = -sy * sp * sr - cy * cr
        G[:, 1, 1] = sy * cp * cr
        G[:, 1, 2] = cy * sp * cr + sy * sr
        G[:, 2, 0] = -cp * sr
        G[:, 2, 1] = -sp * cr
        G[:, 2, 2] = 0.0
        G *= a[:, None, None]
        k = self.drag_per_s
        inv_tau = 1.0 / self.tau_att_s
        v = x[:, 3:6]
        f = np.empty((T, STATE_DIM))
        f[:, 0:3] = v
        f[:, 3:6] = td * a[:, None] - k * v
        f[:, 5] -= self.gravity_mps2
        f[:, 6] = (u[:, 0] - x[:, 6]) * inv_tau
        f[:, 7] = (u[:, 1] - x[:, 7]) * inv_tau
        f[:, 8] = u[:, 2]
        KX = np.zeros((T, STATE_DIM, 13))
        KX[:, 0:3] = X[:, 3:6]
        KX[:, 3:6] = G @ X[:, 6:9] - k * X[:, 3:6]
        KX[:, 3:6, 12] += td
        KX[:, 6:8] = -inv_tau * X[:, 6:8]
        KX[:, 6, 9] += inv_tau
        KX[:, 7, 10] += inv_tau
        KX[:, 8, 11] = 1.0
        return f, KX

    def linearize_np(self, s_bar: np.ndarray, u_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`linearize` for one trajectory in float64 numpy: ``s_bar (T, 9)``, ``u_bar (T, 4)`` ->
        ``A (T, 9, 9)``, ``B (T, 9, 4)``, ``c (T, 9)`` (the same RK4 derivatives; the planner's state QP is solved on
        the CPU, and at T ~ 16 numpy's per-operation cost is a fraction of torch's). Tested equal to :meth:`linearize`.
        """
        s_bar = np.asarray(s_bar, dtype=float)
        u_bar = np.asarray(u_bar, dtype=float)
        if s_bar.ndim != 2 or s_bar.shape[1] != STATE_DIM or u_bar.shape != (s_bar.shape[0], INPUT_DIM):
            raise ValueError(f"linearize_np: expected s_bar (T, 9) and u_bar (T, 4), got {s_bar.shape} and "
                             f"{u_bar.shape}")
        T = s_bar.shape[0]
        h = self.dt_s / self.substeps
        x = s_bar
        X = np.zeros((T, STATE_DIM, 13))
        X[:, :, :STATE_DIM] = np.eye(STATE_DIM)
        for _ in range(self.substeps):
            k1, K1 = self._stage_np(x, u_bar, X)
            k2, K2 = self._stage_np(x + 0.5 * h * k1, u_bar, X + 0.5 * h * K1)
            k3, K3 = self._stage_np(x + 0.5 * h * k2, u_bar, X + 0.5 * h * K2)
            k4, K4 = self._stage_np(x + h * k3, u_bar, X + h * K3)
            w = h / 6.0
            x = x + w * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            X = X + w * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
        A, B = X[:, :, :STATE_DIM], X[:, :, STATE_DIM:]
        c = x - np.einsum("tij,tj->ti", A, s_bar) - np.einsum("tij,tj->ti", B, u_bar)
        return A, B, c

    def linearize(self, s_bar: torch.Tensor, u_bar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Affine model about a nominal: ``s_{t+1} ~= A_t s_t + B_t u_t + c_t``.

        ``s_bar (..., T, 9)``, ``u_bar (..., T, 4)`` -> ``A (..., T, 9, 9)``, ``B (..., T, 9, 4)``, ``c (..., T, 9)``
        with ``c_t = step(s_bar_t, u_bar_t) - A_t s_bar_t - B_t u_bar_t`` (exact at the nominal).
        """
        _check_last("s_bar", s_bar, STATE_DIM)
        _check_last("u_bar", u_bar, INPUT_DIM)
        if s_bar.shape[:-1] != u_bar.shape[:-1]:
            raise ValueError(
                f"linearize: s_bar {tuple(s_bar.shape)} and u_bar {tuple(u_bar.shape)} must share leading dims"
            )
        u_bar = u_bar.to(dtype=s_bar.dtype, device=s_bar.device)
        x1, A, B = self.step_and_jacobians(s_bar, u_bar)
        c = x1 - (A @ s_bar[..., None])[..., 0] - (B @ u_bar[..., None])[..., 0]
        return A, B, c

"""The plant's rigid-body dynamics and controllers: rotorpy 3.0's equations without per-call overhead, and the
autopilots' prioritised motor allocation (:mod:`sim.plant` integrates them). Quaternions here are rotorpy's
scalar-last ``(x, y, z, w)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of one scalar-last quaternion. The scalar form of
    :func:`flightstack.rotations.quat_to_rotation_matrix` (same entries to 1e-15), kept here: it runs several
    times per RK4 stage in the plant's inner loop, where the vectorised version costs 6x as long."""
    x, y, z, w = q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class LeanModel:
    """rotorpy 3.0's ``Multirotor._s_dot_fn``, ``SE3Control.update`` and the ``cmd_ctatt`` attitude loop, written
    without per-call scipy/array-API overhead (about 5x faster). Same equations and parameters; the tests compare
    each function with rotorpy's own at random states (agreement to ~1e-12)."""

    def __init__(self, vehicle: Any, controller: Any) -> None:
        v = vehicle
        self.m = float(v.mass)
        self.g = float(v.g)
        self.I = np.array(v.inertia, dtype=float)
        self.I_inv = np.array(v.inv_inertia, dtype=float)
        self.k_eta, self.k_m = float(v.k_eta), float(v.k_m)
        self.k_h, self.k_flap = float(v.k_h), float(v.k_flap)
        self.rotor_drag = np.array([v.k_d, v.k_d, v.k_z], dtype=float)
        self.c_d = np.array([v.c_Dx, v.c_Dy, v.c_Dz], dtype=float)
        self.tau_m = float(v.tau_m)
        self.r = np.array(v.rotor_geometry, dtype=float)  # (4, 3) rotor positions, body
        self.rx, self.ry, self.rz = (self.r[:, i].copy() for i in range(3))
        self.rotor_dir = np.asarray(v.rotor_dir, dtype=float)
        self.aero = bool(v.aero)
        self.ground = bool(v._enable_ground)
        self.veh_TM_to_f = np.array(v.TM_to_f, dtype=float)
        self.veh_kp_att, self.veh_kd_att = float(v.kp_att), float(v.kd_att)
        c = controller
        self.kp_pos = np.asarray(c.kp_pos, dtype=float)
        self.kd_pos = np.asarray(c.kd_pos, dtype=float)
        self.kp_att, self.kd_att = float(c.kp_att), float(c.kd_att)
        self.ctl_TM_to_f = np.array(c.TM_to_f, dtype=float)

    def s_dot(self, s: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """d/dt of rotorpy's packed state (x, v, q_xyzw, w, wind, rotor speeds) for constant motor commands."""
        v, q, w, wind, rs = s[3:6], s[6:10], s[10:13], s[13:16], s[16:20]
        R = _quat_xyzw_to_R(q)
        out = np.empty(20)
        out[0:3] = v
        q0, q1, q2, q3 = q
        wx, wy, wz = w
        out[6] = 0.5 * (q3 * wx - q2 * wy + q1 * wz)
        out[7] = 0.5 * (q2 * wx + q3 * wy - q0 * wz)
        out[8] = 0.5 * (-q1 * wx + q0 * wy + q3 * wz)
        out[9] = 0.5 * (-q0 * wx - q1 * wy - q2 * wz)
        va = R.T @ (v - wind)
        rx, ry, rz = self.rx, self.ry, self.rz
        # local airspeed at each rotor hub: va + w x r_k (components, (4,) each)
        lax = va[0] + (wy * rz - wz * ry)
        lay = va[1] + (wz * rx - wx * rz)
        laz = va[2] + (wx * ry - wy * rx)
        rs2 = rs * rs
        Fz = self.k_eta * rs2  # per-rotor body force components
        if self.aero:
            kd, kz = self.rotor_drag[0], self.rotor_drag[2]
            Fx = -kd * rs * lax
            Fy = -kd * rs * lay
            Fz = Fz - kz * rs * laz + self.k_h * (lax * lax + lay * lay)
            D = -math.sqrt(float(va @ va)) * self.c_d * va
            m_flap_x = -self.k_flap * float(rs @ lay)
            m_flap_y = self.k_flap * float(rs @ lax)
        else:
            Fx = Fy = np.zeros(4)
            D = np.zeros(3)
            m_flap_x = m_flap_y = 0.0
        M = np.array([
            float(ry @ Fz - rz @ Fy) + m_flap_x,
            float(rz @ Fx - rx @ Fz) + m_flap_y,
            float(rx @ Fy - ry @ Fx) + self.k_m * float(self.rotor_dir @ rs2),
        ])
        FB = np.array([Fx.sum(), Fy.sum(), Fz.sum()]) + D
        Fw = R @ FB
        if self.ground and s[2] <= 0.001:
            total_z = Fw[2] - self.m * self.g
            if total_z < 0.0:
                Fw[2] -= total_z
        out[3:6] = Fw / self.m
        out[5] -= self.g
        out[10:13] = self.I_inv @ (M - _cross(w, self.I @ w))
        out[13:16] = 0.0
        out[16:20] = (cmd - rs) / self.tau_m
        return out

    def se3_tm(self, s: np.ndarray, x_des: np.ndarray, v_des: np.ndarray, a_des: np.ndarray, yaw: float,
               yaw_dot: float) -> np.ndarray:
        """SE3Control.update's ``(cmd_thrust, cmd_moment)`` as one (4,) vector (N, N m)."""
        F_des = self.m * (-self.kp_pos * (s[0:3] - x_des) - self.kd_pos * (s[3:6] - v_des) + a_des)
        F_des[2] += self.m * self.g
        R = _quat_xyzw_to_R(s[6:10])
        u1 = float(F_des @ R[:, 2])
        b3 = F_des / math.sqrt(F_des @ F_des)
        b2 = _cross(b3, np.array([math.cos(yaw), math.sin(yaw), 0.0]))
        b2 /= math.sqrt(b2 @ b2)
        b1 = _cross(b2, b3)
        R_des = np.stack([b1, b2, b3], axis=1)
        u2 = self._att_moment(R, R_des, s[10:13], np.array([0.0, 0.0, yaw_dot]), self.kp_att, self.kd_att)
        return np.array([u1, u2[0], u2[1], u2[2]])

    def ctatt_tm(self, s: np.ndarray, q_des_xyzw: np.ndarray, thrust_n: float) -> np.ndarray:
        """The ``cmd_ctatt`` attitude loop's ``(thrust, moment)`` as one (4,) vector (N, N m)."""
        R = _quat_xyzw_to_R(s[6:10])
        R_des = _quat_xyzw_to_R(np.asarray(q_des_xyzw, dtype=float))
        u2 = self._att_moment(R, R_des, s[10:13], np.zeros(3), self.veh_kp_att, self.veh_kd_att)
        return np.array([thrust_n, u2[0], u2[1], u2[2]])

    @staticmethod
    def _speeds(TM_to_f: np.ndarray, TM: np.ndarray, k_eta: float) -> np.ndarray:
        f = TM_to_f @ TM / k_eta
        return np.sign(f) * np.sqrt(np.abs(f))

    def _att_moment(self, R: np.ndarray, R_des: np.ndarray, w: np.ndarray, w_des: np.ndarray, kp: float,
                    kd: float) -> np.ndarray:
        S = 0.5 * (R_des.T @ R - R.T @ R_des)
        att_err = np.array([-S[1, 2], S[0, 2], -S[0, 1]])
        return self.I @ (-kp * att_err - kd * (w - w_des)) + _cross(w, self.I @ w)

    def se3(self, s: np.ndarray, x_des: np.ndarray, v_des: np.ndarray, a_des: np.ndarray, yaw: float,
            yaw_dot: float) -> np.ndarray:
        """SE3Control.update(...)["cmd_motor_speeds"]."""
        return self._speeds(self.ctl_TM_to_f, self.se3_tm(s, x_des, v_des, a_des, yaw, yaw_dot), self.k_eta)

    def ctatt(self, s: np.ndarray, q_des_xyzw: np.ndarray, thrust_n: float) -> np.ndarray:
        """Multirotor.get_cmd_motor_speeds for control_abstraction='cmd_ctatt'."""
        return self._speeds(self.veh_TM_to_f, self.ctatt_tm(s, q_des_xyzw, thrust_n), self.k_eta)


def prioritized_rotor_thrusts(TM_to_f: np.ndarray, TM: np.ndarray, f_min: float, f_max: float) -> np.ndarray:
    """Rotor thrusts ``(4,)`` (N) for collective thrust and moments ``TM = (T, Mx, My, Mz)`` with an autopilot's
    allocation priorities (PX4's sequential desaturation, ArduCopter's motor mixer): roll/pitch and thrust first
    (the roll/pitch part scaled down only if its spread exceeds the rotors' range, then the collective shifted into
    the range), yaw last with the headroom that is left. rotorpy's plain ``TM_to_f @ TM`` followed by clipping
    turns a saturating yaw demand into a collective-thrust surge instead (measured: a 6 deg yaw step at hover drove
    two rotors to 0 and two to 1300 rad/s, 3.7x hover thrust, and the vehicle climbed at 19 m/s^2 and rolled 49 deg)."""
    TM = np.asarray(TM, dtype=float)
    col = TM_to_f @ np.array([TM[0], 0.0, 0.0, 0.0])
    rp = TM_to_f @ np.array([0.0, TM[1], TM[2], 0.0])
    yaw = TM_to_f @ np.array([0.0, 0.0, 0.0, TM[3]])
    span = float(rp.max() - rp.min())
    if span > f_max - f_min:
        rp = rp * ((f_max - f_min) / span)
    f = col + rp
    if f.max() > f_max:
        f = f - (f.max() - f_max)
    elif f.min() < f_min:
        f = f + (f_min - f.min())
    k = 1.0
    for fi, yi in zip(f, yaw, strict=True):
        if yi > 1e-12:
            k = min(k, (f_max - fi) / yi)
        elif yi < -1e-12:
            k = min(k, (f_min - fi) / yi)
    return f + max(k, 0.0) * yaw

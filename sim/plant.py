"""Simulated quadrotor plant: rotorpy's Multirotor plus the autopilot's tracking controller.

Frames (checked against rotorpy 3.0's source): rotorpy's world is z-up with gravity along -z and its
quaternions are scipy's scalar-last ``[x, y, z, w]`` for the body-to-world rotation; the body frame has
thrust along +z and the heading along +x (the controller builds ``b1`` from ``(cos yaw, sin yaw, 0)``),
i.e. rotorpy's world is our ENU and its body is our FLU. The only conversion at this boundary is the
quaternion order: ``quat_wxyz = (w, x, y, z)``.

Setpoints follow PX4's trajectory-setpoint semantics (NaN = not set, per axis):

- position set: position feedback, velocity (feed-forward) default 0;
- position NaN, velocity set: velocity tracking only on that axis;
- position and velocity NaN, acceleration set: acceleration feed-forward only;
- nothing set on an axis: brake (velocity 0);
- yaw NaN and yaw rate NaN: hold the yaw captured when the setpoint arrived; yaw NaN with a yaw rate:
  the yaw target is integrated at that rate.

The tracking controller is rotorpy's ``SE3Control`` (geometric controller, Lee et al. 2010) with the
position error saturated (like PX4's velocity limits) so large steps do not flip the vehicle, and the thrust
direction kept within ``max_tilt_rad`` of vertical (PX4's ``MPC_TILTMAX_AIR``, 45 deg by default): where the
controller's total acceleration command would tilt further, its horizontal part is cut, the vertical part kept
(PX4 prioritises vertical control the same way), and the velocity integral is frozen meanwhile; under a strong
descent demand the attitude is built against g / 2, as PX4 builds it against g (see ``_limit_tilt``).
Integration: fixed-step RK4 of rotorpy's ``Multirotor._s_dot_fn`` (rotor dynamics, parasitic and rotor
drag, translational lift; by default a lean re-implementation of the same equations,
:class:`sim.plant_dynamics.LeanModel`)
with the controller's motor command held over each step (as rotorpy's ``simulate`` does), substepped so
the motor time constant stays resolved. ``acc_enu_mps2`` is the mean acceleration over the last step.
Deterministic: the only
randomness (optional wind gusts) comes from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from flightstack.rotations import quat_from_yaw
from sim.plant_dynamics import LeanModel, prioritized_rotor_thrusts

__all__ = ["GRAVITY_MPS2", "Plant", "PlantError", "PlantState", "RotorpyPlant", "prioritized_rotor_thrusts",
           "yaw_from_quat_wxyz"]

logger = logging.getLogger(__name__)

GRAVITY_MPS2 = 9.81  # rotorpy's value


class PlantError(ValueError):
    """Invalid plant input (shape, non-finite value, unknown option)."""


@dataclass(frozen=True)
class PlantState:
    """Ground-truth plant state. ENU world, FLU body, quaternion (w, x, y, z) body -> world."""

    t_s: float
    pos_enu_m: np.ndarray  # (3,)
    vel_enu_mps: np.ndarray  # (3,)
    quat_wxyz: np.ndarray  # (4,)
    omega_flu_radps: np.ndarray  # (3,) body rates in the body frame
    acc_enu_mps2: np.ndarray  # (3,) kinematic acceleration (gravity included)
    on_ground: bool = False
    armed: bool = True
    rotor_speeds_radps: np.ndarray = field(default_factory=lambda: np.zeros(4))

    @property
    def yaw_rad(self) -> float:
        """Heading in ENU (0 = east, counter-clockwise positive)."""
        return yaw_from_quat_wxyz(self.quat_wxyz)


@runtime_checkable
class Plant(Protocol):
    """What the lockstep simulator and the mock autopilot drive."""

    def reset(self, pos_enu_m: Sequence[float], yaw_rad: float = 0.0) -> PlantState: ...

    def set_setpoint(self, setpoint: Any) -> None: ...

    def step(self, dt_s: float) -> PlantState: ...

    @property
    def state(self) -> PlantState: ...


def yaw_from_quat_wxyz(q: Sequence[float]) -> float:
    """ENU yaw (rotation about world z) of a body -> world quaternion (w, x, y, z).

    The scalar form of :func:`flightstack.rotations.yaw_from_quat` (same formula; ``math.atan2`` instead of
    ``np.arctan2``: 5x faster per call, and it keeps the plant's trajectories bit-identical: the two differ by
    one ulp for some inputs, and this yaw feeds the plant's and the mock autopilots' yaw targets)."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _vec(name: str, value: Any, n: int, *, allow_nan: bool) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise PlantError(f"{name}: expected {n} numbers, got {value!r}") from exc
    if arr.shape != (n,):
        raise PlantError(f"{name}: expected shape ({n},), got {arr.shape}")
    if allow_nan:
        if np.isinf(arr).any():
            raise PlantError(f"{name}: infinite entries in {arr.tolist()} (NaN means 'not set')")
    elif not np.isfinite(arr).all():
        raise PlantError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


def _scalar(name: str, value: Any, *, allow_nan: bool) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise PlantError(f"{name}: expected a number, got {value!r}") from exc
    if math.isinf(v) or (math.isnan(v) and not allow_nan):
        raise PlantError(f"{name}: expected a finite number, got {v}")
    return v


def _pack(state: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([state["x"], state["v"], state["q"], state["w"], state["wind"], state["rotor_speeds"]])


@dataclass
class _TrajectoryTarget:
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    yaw: float  # NaN = not set
    yaw_rate: float  # NaN = not set


@dataclass
class _AttitudeTarget:
    quat_wxyz: np.ndarray
    thrust_acc_mps2: float


class RotorpyPlant:
    """rotorpy Multirotor (AscTec Hummingbird parameters by default) + SE3 tracking controller.

    Args:
        seed: seeds the wind gusts (the only randomness).
        wind: ``None`` (calm), a constant wind vector (3,) in ENU m/s, or a rotorpy-style wind object
            with ``update(t_s, pos_enu_m) -> (3,)``.
        rate_hz: controller rate (one motor command per ``1/rate_hz``); the integrator substeps so its
            step is at most ``max_integration_step_s``.
        gust_std_mps: standard deviation of a seeded Ornstein-Uhlenbeck gust added to ``wind``.
        gust_tau_s: gust correlation time.
        quad_params: rotorpy parameter dict (default: rotorpy's hummingbird, 0.5 kg, 0.34 m motor to motor).
        max_pos_err_xy_m, max_pos_err_z_m: saturation of the position error fed to the controller.
        max_tilt_rad: largest angle between the commanded thrust and vertical in trajectory mode (PX4's
            ``MPC_TILTMAX_AIR``, default 45 deg); ``None``: no limit (rotorpy's SE3 controller as it is).
        ki_vel: integral gain on the velocity-loop error (PX4-like; removes the drag/wind offset),
            its acceleration contribution saturated at ``max_integral_acc_mps2``; frozen on the ground and
            while the position error is saturated (anti-windup). Defaults: PX4's MPC_XY/Z_VEL_I_ACC.
        record: keep the ground-truth trajectory (t, pos, quat) at plant rate, see ``history()``.
        mixer: ``"prioritized"`` (default: roll/pitch and thrust before yaw, as PX4 and ArduPilot allocate, see
            :func:`prioritized_rotor_thrusts`) or ``"rotorpy"`` (rotorpy's unprioritized ``TM_to_f`` and clipping).
        dynamics: ``"lean"`` (default: rotorpy's equations re-implemented without per-call overhead, checked
            against rotorpy in the tests) or ``"rotorpy"`` (call rotorpy's own functions; about 5x slower).
    """

    def __init__(
        self,
        seed: int = 0,
        wind: Any = None,
        rate_hz: float = 200.0,
        *,
        gust_std_mps: float = 0.0,
        gust_tau_s: float = 2.0,
        quad_params: dict | None = None,
        max_pos_err_xy_m: float = 1.5,
        max_pos_err_z_m: float = 1.0,
        max_tilt_rad: float | None = math.radians(45.0),
        ki_vel: Sequence[float] = (0.4, 0.4, 2.0),
        max_integral_acc_mps2: float = 3.0,
        max_integration_step_s: float = 0.0025,
        aero: bool = True,
        record: bool = False,
        dynamics: str = "lean",
        mixer: str = "prioritized",
    ) -> None:
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.vehicles.hummingbird_params import quad_params as hummingbird
        from rotorpy.vehicles.multirotor import Multirotor

        rate_hz = _scalar("rate_hz", rate_hz, allow_nan=False)
        if rate_hz <= 0.0 or rate_hz > 10_000.0:
            raise PlantError(f"rate_hz: expected 0 < rate_hz <= 10000, got {rate_hz}")
        if gust_std_mps < 0.0 or gust_tau_s <= 0.0:
            raise PlantError(f"gust: expected std >= 0 and tau > 0, got {gust_std_mps}, {gust_tau_s}")
        self.seed = int(seed)
        self.rate_hz = rate_hz
        self.dt_s = 1.0 / rate_hz
        self.params = copy.deepcopy(quad_params if quad_params is not None else hummingbird)
        self.mass_kg = float(self.params["mass"])
        self._vehicle = Multirotor(self.params, control_abstraction="cmd_motor_speeds", aero=aero,
                                   enable_ground=True)
        self._controller = SE3Control(self.params)
        if dynamics not in ("lean", "rotorpy"):
            raise PlantError(f"dynamics: {dynamics!r}, expected 'lean' or 'rotorpy'")
        if mixer not in ("prioritized", "rotorpy"):
            raise PlantError(f"mixer: {mixer!r}, expected 'prioritized' or 'rotorpy'")
        self.mixer = mixer
        # rotorpy's controller equations (also what the prioritized mixer allocates from, in both dynamics modes)
        self._eqs = LeanModel(self._vehicle, self._controller)
        self._lean = self._eqs if dynamics == "lean" else None
        k_eta = float(self.params["k_eta"])
        self._f_min = k_eta * float(self.params["rotor_speed_min"]) ** 2  # rotor thrust range (N)
        self._f_max = k_eta * float(self.params["rotor_speed_max"]) ** 2
        self._hover_speed = math.sqrt(self.mass_kg * GRAVITY_MPS2 / (4.0 * float(self.params["k_eta"])))
        self.max_thrust_acc_mps2 = (4.0 * float(self.params["k_eta"]) * float(self.params["rotor_speed_max"]) ** 2
                                    / self.mass_kg)
        self._n_sub = max(1, math.ceil(self.dt_s / max_integration_step_s - 1e-9))
        self._max_err = np.array([max_pos_err_xy_m, max_pos_err_z_m])
        if max_tilt_rad is None:
            self._tan_tilt = None
        else:
            tilt = _scalar("max_tilt_rad", max_tilt_rad, allow_nan=False)
            if not 0.0 < tilt < math.pi / 2:
                raise PlantError(f"max_tilt_rad: expected 0 < max_tilt_rad < pi/2 (or None), got {tilt}")
            self._tan_tilt = math.tan(tilt)
        self.max_tilt_rad = max_tilt_rad
        self._tilt_limited = False
        self._ki = _vec("ki_vel", ki_vel, 3, allow_nan=False)
        self._max_int = float(max_integral_acc_mps2)
        self._kp = np.asarray(self._controller.kp_pos, dtype=float)
        self._kd = np.asarray(self._controller.kd_pos, dtype=float)
        if wind is None:
            self._wind_fn = None
            self._wind_const = np.zeros(3)
        elif hasattr(wind, "update"):
            self._wind_fn = wind
            self._wind_const = np.zeros(3)
        else:
            self._wind_fn = None
            self._wind_const = _vec("wind", wind, 3, allow_nan=False)
        self._gust_std = float(gust_std_mps)
        self._gust_tau = float(gust_tau_s)
        self._record = record
        self.reset(np.zeros(3))

    # ------------------------------------------------------------------ state
    def reset(self, pos_enu_m: Sequence[float], yaw_rad: float = 0.0, *, armed: bool = True) -> PlantState:
        """Place the vehicle at rest at ``pos_enu_m`` with rotors at hover speed, holding that pose."""
        pos = _vec("pos_enu_m", pos_enu_m, 3, allow_nan=False)
        yaw = _scalar("yaw_rad", yaw_rad, allow_nan=False)
        pos[2] = max(pos[2], 0.0)
        q = quat_from_yaw(yaw)
        self._s = {
            "x": pos.copy(),
            "v": np.zeros(3),
            "q": np.array([q[1], q[2], q[3], q[0]]),
            "w": np.zeros(3),
            "wind": np.zeros(3),
            "rotor_speeds": np.full(4, self._hover_speed if armed else 0.0),
        }
        self._t = 0.0
        self._rng = np.random.default_rng(self.seed)
        self._gust = np.zeros(3)
        self._armed = bool(armed)
        self._traj = _TrajectoryTarget(pos.copy(), np.zeros(3), np.zeros(3), yaw, math.nan)
        self._yaw_target = yaw
        self._att: _AttitudeTarget | None = None
        self._int_acc = np.zeros(3)
        self._cmd = np.full(4, self._hover_speed if armed else 0.0)
        self._hist_t: list[float] = []
        self._hist_pos: list[np.ndarray] = []
        self._hist_q: list[np.ndarray] = []
        self._s["wind"] = self._wind(self._t, self._s["x"])
        self._acc = np.zeros(3)
        self._log_sample()
        return self.state

    @property
    def state(self) -> PlantState:
        s, t, acc = self._s, self._t, self._acc  # the step replaces these objects whole (never mutates them)
        q = s["q"]
        return PlantState(
            t_s=t,
            pos_enu_m=s["x"].copy(),
            vel_enu_mps=s["v"].copy(),
            quat_wxyz=np.array([q[3], q[0], q[1], q[2]]),
            omega_flu_radps=s["w"].copy(),
            acc_enu_mps2=acc.copy(),
            on_ground=bool(s["x"][2] <= 1e-3),
            armed=self._armed,
            rotor_speeds_radps=s["rotor_speeds"].copy(),
        )

    @property
    def hover_speed_radps(self) -> float:
        return self._hover_speed

    @property
    def armed(self) -> bool:
        return self._armed

    def set_armed(self, armed: bool) -> None:
        """Disarmed: motors commanded to zero (the vehicle drops and rests on the ground)."""
        if armed and not self._armed:
            # arm holding the current pose
            st = self.state
            self._traj = _TrajectoryTarget(st.pos_enu_m, np.zeros(3), np.zeros(3), st.yaw_rad, math.nan)
            self._yaw_target = st.yaw_rad
            self._att = None
        self._armed = bool(armed)

    # -------------------------------------------------------------- setpoints
    def set_setpoint(self, setpoint: Any) -> None:
        """PX4 trajectory setpoint (``TrajectorySetpoint``-like: ``pos_enu_m``, ``vel_enu_mps``,
        ``acc_enu_mps2`` (3,), ``yaw_rad``, ``yaw_rate_radps``; NaN = not set)."""
        pos = _vec("pos_enu_m", getattr(setpoint, "pos_enu_m", [math.nan] * 3), 3, allow_nan=True)
        vel = _vec("vel_enu_mps", getattr(setpoint, "vel_enu_mps", [math.nan] * 3), 3, allow_nan=True)
        acc = _vec("acc_enu_mps2", getattr(setpoint, "acc_enu_mps2", [math.nan] * 3), 3, allow_nan=True)
        yaw = _scalar("yaw_rad", getattr(setpoint, "yaw_rad", math.nan), allow_nan=True)
        yaw_rate = _scalar("yaw_rate_radps", getattr(setpoint, "yaw_rate_radps", math.nan), allow_nan=True)
        if not math.isnan(yaw):
            self._yaw_target = yaw
        elif self._att is not None:
            self._yaw_target = self.state.yaw_rad
        self._traj = _TrajectoryTarget(pos, vel, acc, yaw, yaw_rate)
        self._att = None

    def set_attitude_setpoint(self, quat_wxyz: Sequence[float], thrust_acc_mps2: float) -> None:
        """Attitude mode (SET_ATTITUDE_TARGET): body -> world attitude (w, x, y, z) and collective thrust
        as a mass-normalised acceleration along body z (m/s^2, hover = g)."""
        q = _vec("quat_wxyz", quat_wxyz, 4, allow_nan=False)
        n = float(np.linalg.norm(q))
        if not 0.5 < n < 1.5:
            raise PlantError(f"quat_wxyz: expected a unit quaternion, got norm {n:.3g}")
        thrust = _scalar("thrust_acc_mps2", thrust_acc_mps2, allow_nan=False)
        if thrust < 0.0:
            raise PlantError(f"thrust_acc_mps2: expected >= 0, got {thrust}")
        self._att = _AttitudeTarget(q / n, min(thrust, self.max_thrust_acc_mps2))

    # --------------------------------------------------------------- stepping
    def step(self, dt_s: float) -> PlantState:
        """Advance by ``dt_s`` (controller at ``rate_hz``; a non-multiple remainder is a short step)."""
        dt_s = _scalar("dt_s", dt_s, allow_nan=False)
        if dt_s < 0.0:
            raise PlantError(f"dt_s: expected >= 0, got {dt_s}")
        n_full = int(math.floor(dt_s / self.dt_s + 1e-9))
        rest = dt_s - n_full * self.dt_s
        for _ in range(n_full):
            self._step_once(self.dt_s)
        if rest > 1e-9:
            self._step_once(rest)
        return self.state

    def history(self) -> dict[str, np.ndarray]:
        """Recorded ground truth (``record=True``): ``t`` (K,), ``pos_enu`` (K, 3), ``quat_wxyz`` (K, 4)."""
        if not self._hist_t:
            return {"t": np.zeros(0), "pos_enu": np.zeros((0, 3)), "quat_wxyz": np.zeros((0, 4))}
        return {"t": np.array(self._hist_t), "pos_enu": np.array(self._hist_pos),
                "quat_wxyz": np.array(self._hist_q)}

    # -------------------------------------------------------------- internals
    def _wind(self, t: float, x: np.ndarray) -> np.ndarray:
        base = (np.asarray(self._wind_fn.update(t, x), dtype=float) if self._wind_fn is not None
                else self._wind_const)
        return base + self._gust

    def _advance_gust(self, h: float) -> None:
        if self._gust_std <= 0.0:
            return
        a = math.exp(-h / self._gust_tau)
        self._gust = a * self._gust + self._gust_std * math.sqrt(1.0 - a * a) * self._rng.standard_normal(3)

    def _flat_output(self) -> dict[str, Any]:
        s, tr = self._s, self._traj
        x_des = np.where(np.isnan(tr.pos), s["x"], tr.pos)
        err = x_des - s["x"]
        nxy = float(np.linalg.norm(err[:2]))
        if nxy > self._max_err[0]:
            err[:2] *= self._max_err[0] / nxy
        err[2] = float(np.clip(err[2], -self._max_err[1], self._max_err[1]))
        self._saturated = bool(nxy > self._max_err[0] or abs(x_des[2] - s["x"][2]) > self._max_err[1])
        x_des = s["x"] + err
        pos_set = ~np.isnan(tr.pos)
        vel_set = ~np.isnan(tr.vel)
        acc_set = ~np.isnan(tr.acc)
        # velocity target: given value; 0 where position is set (or nothing is set -> brake);
        # the current velocity (no feedback) on acceleration-only axes.
        v_des = np.where(vel_set, tr.vel, np.where(~pos_set & acc_set, s["v"], 0.0))
        a_des = np.where(acc_set, tr.acc, 0.0) + self._int_acc
        yaw_rate = 0.0 if math.isnan(tr.yaw_rate) else tr.yaw_rate
        fo = {"x": x_des, "x_dot": v_des, "x_ddot": a_des, "x_dddot": np.zeros(3), "x_ddddot": np.zeros(3),
              "yaw": self._yaw_target, "yaw_dot": yaw_rate}
        self._tilt_limited = False
        if self._tan_tilt is not None:
            self._limit_tilt(fo)
        return fo

    def _limit_tilt(self, fo: dict[str, Any]) -> None:
        """Keep the SE3 controller's thrust direction within ``max_tilt_rad`` of vertical (in place).

        The controller's force is ``m f`` with ``f = kp e_x + kd e_v + a_des + g z``. Where ``f`` tilts beyond the
        limit, its horizontal part is cut to ``tan(max_tilt) f_z`` (the vertical part is kept, as PX4 prioritises
        vertical control). Under a strong descent demand (``f_z < g / 2``) the tilt is taken from the horizontal
        demand against ``g / 2`` rather than against the small ``f_z`` (PX4 builds its attitude against ``g``):
        otherwise a few tenths of m/s^2 of horizontal demand would swing the attitude to the limit and back, and
        the allocator would raise the collective to make those moments (the vehicle could not descend). The
        vertical part is then ``max(f_z, 0.1 g)`` and the horizontal part shrinks with it; the result is
        continuous with the unlimited command at ``f_z = g / 2``. The command is handed to the controller as a
        pure feed-forward (position and velocity targets at the current state), so the same controller (lean
        or rotorpy's) turns it into thrust and attitude; the velocity integral is frozen while limited."""
        s = self._s
        e_x, e_v = fo["x"] - s["x"], fo["x_dot"] - s["v"]
        f = self._kp * e_x + self._kd * e_v + fo["x_ddot"]
        f_z = float(f[2]) + GRAVITY_MPS2
        f_xy = math.hypot(float(f[0]), float(f[1]))
        z_att = 0.5 * GRAVITY_MPS2  # the tilt is taken against max(f_z, z_att)
        if f_z >= z_att and f_xy <= self._tan_tilt * f_z:
            return
        z_ref = max(f_z, z_att)
        tan_t = min(f_xy / z_ref, self._tan_tilt)
        f_z_out = max(f_z, 0.1 * GRAVITY_MPS2)
        scale = tan_t * f_z_out / f_xy if f_xy > 0.0 else 0.0
        fo["x"], fo["x_dot"] = s["x"].copy(), s["v"].copy()
        fo["x_ddot"] = np.array([f[0] * scale, f[1] * scale, f_z_out - GRAVITY_MPS2])
        self._tilt_limited = True

    @property
    def tilt_limited(self) -> bool:
        """Whether the last controller update changed the command: its tilt cut to ``max_tilt_rad``, or its attitude
        built against ``g / 2`` under a strong descent demand (see ``_limit_tilt``)."""
        return self._tilt_limited

    def _integrate(self, h: float, fo: dict[str, Any] | None) -> None:
        """Integral action on the velocity-loop error ``kp/kd * e_pos + e_vel`` (trajectory mode)."""
        if not self._armed or self._att is not None or self._s["x"][2] <= 1e-3:
            return
        if fo is None:
            fo = self._flat_output()
        if self._saturated or self._tilt_limited:
            return
        tr = self._traj
        fb = ~np.isnan(tr.pos) | ~np.isnan(tr.vel) | np.isnan(tr.acc)  # axes with velocity feedback
        e = self._kp / self._kd * (fo["x"] - self._s["x"]) + (fo["x_dot"] - self._s["v"])
        self._int_acc = np.where(fb, np.clip(self._int_acc + self._ki * e * h, -self._max_int, self._max_int),
                                 0.0)

    def _motor_command(self, flat: dict[str, Any] | None = None) -> np.ndarray:
        if not self._armed:
            return np.zeros(4)
        cmd = self._rotorpy_speeds(flat) if self.mixer == "rotorpy" else self._prioritized_speeds(flat)
        return np.clip(np.asarray(cmd, dtype=float), self.params["rotor_speed_min"], self.params["rotor_speed_max"])

    def _prioritized_speeds(self, flat: dict[str, Any] | None) -> np.ndarray:
        """Motor speeds from the controller's thrust and moments (rotorpy's equations, ``LeanModel``) through
        :func:`prioritized_rotor_thrusts`."""
        eqs, s = self._eqs, _pack(self._s)
        if self._att is not None:
            q = self._att.quat_wxyz
            TM = eqs.ctatt_tm(s, np.array([q[1], q[2], q[3], q[0]]), self.mass_kg * self._att.thrust_acc_mps2)
            TM_to_f = eqs.veh_TM_to_f
        else:
            fo = self._flat_output() if flat is None else flat
            TM = eqs.se3_tm(s, fo["x"], fo["x_dot"], fo["x_ddot"], fo["yaw"], fo["yaw_dot"])
            TM_to_f = eqs.ctl_TM_to_f
        f = prioritized_rotor_thrusts(TM_to_f, TM, self._f_min, self._f_max)
        return np.sqrt(np.maximum(f, 0.0) / eqs.k_eta)

    def _rotorpy_speeds(self, flat: dict[str, Any] | None) -> np.ndarray:
        """rotorpy's own motor speeds (``TM_to_f @ TM``, clipped by the caller): lean or rotorpy's functions."""
        veh, lean = self._vehicle, self._lean
        if self._att is not None:
            q = self._att.quat_wxyz
            q_xyzw = np.array([q[1], q[2], q[3], q[0]])
            thrust_n = self.mass_kg * self._att.thrust_acc_mps2
            if lean is not None:
                return lean.ctatt(_pack(self._s), q_xyzw, thrust_n)
            veh.control_abstraction = "cmd_ctatt"
            try:
                return veh.get_cmd_motor_speeds(self._s, {"cmd_thrust": thrust_n, "cmd_q": q_xyzw})
            finally:
                veh.control_abstraction = "cmd_motor_speeds"
        fo = self._flat_output() if flat is None else flat
        if lean is not None:
            return lean.se3(_pack(self._s), fo["x"], fo["x_dot"], fo["x_ddot"], fo["yaw"], fo["yaw_dot"])
        return self._controller.update(self._t, self._s, fo)["cmd_motor_speeds"]

    def _step_once(self, h: float) -> None:
        from rotorpy.vehicles.multirotor import Multirotor

        veh = self._vehicle
        tr = self._traj
        if self._att is None and math.isnan(tr.yaw) and not math.isnan(tr.yaw_rate):
            self._yaw_target = math.remainder(self._yaw_target + tr.yaw_rate * h, 2.0 * math.pi)
        self._s = dict(self._s, wind=self._wind(self._t, self._s["x"]))
        fo = self._flat_output() if (self._armed and self._att is None) else None
        cmd = self._motor_command(fo)
        self._cmd = cmd
        self._integrate(h, fo)
        if self._lean is not None:
            lean = self._lean

            def f(s_: np.ndarray) -> np.ndarray:
                return lean.s_dot(s_, cmd)
        else:
            def f(s_: np.ndarray) -> np.ndarray:
                return veh._s_dot_fn(0.0, s_, cmd)
        s = Multirotor._pack_state(self._s)
        v0 = s[3:6].copy()
        hs = h / self._n_sub
        for _ in range(self._n_sub):
            k1 = f(s)
            k2 = f(s + 0.5 * hs * k1)
            k3 = f(s + 0.5 * hs * k2)
            k4 = f(s + hs * k3)
            s = s + (hs / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            s[6:10] /= np.linalg.norm(s[6:10])
            st = Multirotor._unpack_state(s)
            if veh._on_ground(st):
                st = veh._handle_vehicle_on_ground(st)
                s = Multirotor._pack_state(st)
        st = {k: np.array(v, dtype=float) for k, v in Multirotor._unpack_state(s).items()}
        st["rotor_speeds"] = np.clip(st["rotor_speeds"], self.params["rotor_speed_min"],
                                     self.params["rotor_speed_max"])
        self._acc = (st["v"] - v0) / h  # mean acceleration over the step

        self._s = st
        self._t += h
        self._advance_gust(h)
        self._log_sample()

    def _log_sample(self) -> None:
        if self._record:
            q = self._s["q"]
            self._hist_t.append(self._t)
            self._hist_pos.append(self._s["x"].copy())
            self._hist_q.append(np.array([q[3], q[0], q[1], q[2]]))

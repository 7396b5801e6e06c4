"""What an optimizer gets and returns under the supervisor (:mod:`~flightstack.planners.supervisor`): the
:class:`Scene` of a call's obstacles, the :class:`Problem` of one MPC step, the :class:`Candidate` it answers and the
:class:`Optimizer` protocol."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from flightstack.geometry import Polytope
from flightstack.planners.base import MovingObstacle, Plan, PlanStatus
from flightstack.planners.clearance import NO_CLEARANCE, Clearance
from flightstack.planners.obstacle_select import ObstacleSelection
from flightstack.planners.safety import ObstaclePack, SafetyReport

__all__ = ["Candidate", "Optimizer", "Problem", "Scene", "make_scene"]


@dataclass
class Scene:
    """The selected obstacles of one call: ``obstacles`` (as they are at ``t0_s``, grown by the call's
    ``clearance``: what the optimizer plans around and the exact check tests), their ``keys``, ``movers`` (per
    obstacle its motion, None = static), ``pack`` (padded arrays of ``obstacles``; with moving obstacles ``pack.trans
    (T, M, 3)`` holds their translations at the predicted steps t = 1..T), ``true_obstacles`` (not grown) and
    ``faces`` (the padding); ``waived``: the vehicle is already inside the clearance, plans are checked against the
    true obstacles."""

    obstacles: list[Polytope]
    keys: tuple[str, ...]
    movers: tuple[MovingObstacle | None, ...]
    t0_s: float
    pack: ObstaclePack
    selection: ObstacleSelection | None = None
    clearance: Clearance = NO_CLEARANCE
    true_obstacles: list[Polytope] | None = None
    faces: int = 6
    waived: bool = False
    _true_pack: ObstaclePack | None = None
    _static: Scene | None = None

    @property
    def true_pack(self) -> ObstaclePack:
        """The obstacles not grown (static arrays), built on first use."""
        if self.true_obstacles is None:
            return self.pack
        if self._true_pack is None:
            self._true_pack = ObstaclePack.from_obstacles(self.true_obstacles, self.faces)
        return self._true_pack

    @property
    def M(self) -> int:
        return len(self.obstacles)

    def static_part(self) -> Scene:
        """This scene without its moving obstacles (itself when it has none; built once): what a stop is checked
        against, since stopping is no refuge from an obstacle that moves into the vehicle."""
        if all(m is None for m in self.movers):
            return self
        if self._static is None:
            keep = [j for j, m in enumerate(self.movers) if m is None]
            obs = [self.obstacles[j] for j in keep]
            true = None if self.true_obstacles is None else [self.true_obstacles[j] for j in keep]
            self._static = replace(self, obstacles=obs, keys=tuple(self.keys[j] for j in keep),
                                   movers=(None,) * len(keep), pack=ObstaclePack.from_obstacles(obs, self.faces),
                                   true_obstacles=true, _true_pack=None, _static=None)
        return self._static

    def translations(self, t_s: np.ndarray) -> np.ndarray | None:
        """Translations ``(S, M, 3)`` of the obstacles at times ``t_s (S,)`` relative to the state time; None when
        all are static."""
        if not any(m is not None for m in self.movers):
            return None
        t_s = np.asarray(t_s, dtype=float)
        out = np.zeros((t_s.shape[0], self.M, 3))
        for j, m in enumerate(self.movers):
            if m is not None:
                out[:, j] = m.translation_at(t_s) - m.translation_at(self.t0_s)[None]
        return out


def make_scene(chosen: list[Polytope], movers: list[MovingObstacle | None] | None, t0_s: float, dt_s: float,
               horizon: int, obstacle_faces: int, keys: tuple[str, ...] | None = None,
               selection: ObstacleSelection | None = None,
               grow: Callable[[Polytope], Polytope] | None = None, clearance: Clearance = NO_CLEARANCE) -> Scene:
    """A :class:`Scene` of the obstacles ``chosen`` (as they are at ``t0_s``; ``movers[j]`` obstacle j's motion,
    None = static) padded to ``obstacle_faces``; with moving obstacles the pack holds their translations at the
    ``horizon`` predicted steps of ``dt_s``; ``grow(obstacle)``: the obstacle grown by ``clearance`` (what the
    optimizer and the check see)."""
    grown = [grow(o) for o in chosen] if grow is not None else list(chosen)
    pack = ObstaclePack.from_obstacles(grown, obstacle_faces)
    scene = Scene(grown, tuple(keys) if keys is not None else tuple(o.name for o in chosen),
                  tuple(movers) if movers is not None else (), float(t0_s), pack, selection,
                  clearance if grow is not None else NO_CLEARANCE, list(chosen) if grow is not None else None,
                  obstacle_faces)
    tr = scene.translations(t0_s + dt_s * np.arange(1, horizon + 1))
    if tr is not None:
        scene.pack = pack.with_translations(tr)
    return scene


@dataclass
class Problem:
    """One MPC step for an optimizer: the measured state ``s0 (9,)`` at ``t_s``, the governed reference window
    ``s_ref (T+1, 9)``, the ``scene``, the previous plan sent (``prev_plan``, None after a reset), the call's start
    and deadline (``time.perf_counter`` seconds), the supervisor's exact check ``check(states, t_offset_steps=0)
    -> SafetyReport`` with its expected duration ``check_time_s()``, and ``z_min_m (T,)``: the floor's lower bounds
    on the planned height at steps 1..T (:meth:`~flightstack.planners.floor.Floor.com_lower_bounds`; None = no
    floor), for the optimizer's state bounds."""

    t_s: float
    s0: np.ndarray
    s_ref: np.ndarray
    scene: Scene
    prev_plan: Plan | None
    t_start_s: float
    deadline_s: float
    check: Callable[..., SafetyReport]
    check_time_s: Callable[[], float]
    z_min_m: np.ndarray | None = None


@dataclass
class Candidate:
    """An optimizer's answer: ``states (T+1, 9)`` (the inputs rolled out through the prediction model from
    ``s0``), ``inputs (T, 4)``, ``status`` (CONVERGED, MAX_ITERATIONS, DEADLINE or FAILED), ``iterations``,
    ``failure`` (non-empty: no usable candidate), ``report`` (the exact check of ``states`` when the optimizer ran
    it), ``label`` / ``summary`` / ``message`` (texts: "ADMM plan", "after 12 iterations (CONVERGED)", what an
    accepted plan says), ``note`` (appended to an accepted plan's message), counters, and ``warm``: what the
    optimizer continues from on the next call (the supervisor hands it back)."""

    states: np.ndarray
    inputs: np.ndarray
    status: PlanStatus
    iterations: int = 0
    failure: str = ""
    report: SafetyReport | None = None
    label: str = "plan"
    summary: str = ""
    message: str = ""
    note: str = ""
    residuals: dict[str, float] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    n_lcps: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    warm: Any = None


class Optimizer(Protocol):
    """What the supervisor calls. ``config`` (a dataclass; supervisor fields of the same name are read from it),
    ``model`` (prediction model), ``parts`` (robot parts, body frame), ``dt_s``, ``horizon``, ``name``."""

    name: str
    dt_s: float
    horizon: int
    config: Any

    def solve(self, problem: Problem, warm: Any) -> Candidate:
        """One MPC step; never raises on solver trouble (``Candidate.failure``)."""
        ...

    def reset(self) -> None:
        """Forget what the optimizer keeps between calls (new flight)."""
        ...

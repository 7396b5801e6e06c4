"""Simulated perception: the true obstacles inside the sensing box around the vehicle's true pose, over Zenoh.

Runs as its own process (``flightstack perception``). Every ``1 / rate_hz`` s (default 10 Hz) it takes the
vehicle's latest pose (default: the plant's ground truth on ``flightstack/<vehicle>/sim/truth``, see
:mod:`sim.truth`; or the vehicle's own ``flightstack/<vehicle>/state``) and publishes a **full snapshot**
of the local map on ``flightstack/<vehicle>/obstacles`` with :class:`flightstack.bus.ObstaclePublisher`'s
session and schema (``flightstack.obstacles`` v1, H-rep).

What is "inside": an obstacle is sensed when its **true** axis-aligned bounding box intersects the sensing
box (world axes, ENU; default 20 x 20 x 6 m as in the paper, centred on the vehicle position; touching
counts). This is the same rule as :func:`flightstack.planners.obstacle_select.select_obstacles`. Noise
(below) is applied after this decision, so it never changes which obstacles are seen. More than
``BusLimits.max_obstacles`` (64) in the box: the nearest ones are sent (AABB distance), the cap is counted.

Ids are stable: the obstacle's name in the world when all names are valid bus ids and unique, else
``obs<index>`` (``obs00``, ``obs01``, ...; the index in the world list). Snapshots list obstacles in world order.

Options (all seeded by ``seed``, each from its own random stream, so enabling one option does not change
the draws of another):

- noise: per snapshot and obstacle, a translation ``t ~ N(0, translate_std_m^2 I)`` and an inflation
  ``delta = |N(0, inflate_std_m^2)|`` (half-normal, >= 0). Every face offset (unit normals) becomes
  ``b_k + max(a_k . t, 0) + delta``: the published obstacle covers both the true one and its translated
  copy, so noise **never shrinks an obstacle below the truth**. With ``allow_shrink=True`` it is the
  plain noisy estimate ``b_k + a_k . t + s`` with signed ``s ~ N(0, inflate_std_m^2)`` clipped at
  ``-0.5 r`` (``r`` the Chebyshev radius, so the set keeps an interior); it may then miss parts of the truth.
- dropouts: a share ``dropout`` of snapshots is not sent (each tick independently). A dropped snapshot
  still consumes its sequence number, so receivers see the gap in ``seq``.
- late messages: on a share ``late_share`` of snapshots (default all), ``stamp_lag_s`` makes the stamp
  older than the send time, and ``send_delay_s`` holds the snapshot back before sending it (its stamp is
  its creation time). Receivers reject stamps older than the previous accepted one (``out_of_order``) and
  older than ``BusLimits.max_past_s`` (``stamp_past``), as they would for a real late sender.
- ``ttl_s``: time to live attached to every obstacle (default none: valid until the next snapshot).

No pose, or a pose older than ``max_pose_age_s`` (monotonic receive age): nothing is published that tick
(counted as ``no_pose``): perception cannot know what the vehicle sees.
"""

from __future__ import annotations

import heapq
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.bus.obstacles import ObstaclePublisher
from flightstack.bus.schema import ObstacleSnapshot, TrackedObstacle
from flightstack.bus.validate import BusLimits, BusMessageError, get_name
from flightstack.geometry import GeometryError, Polytope

log = logging.getLogger(__name__)

__all__ = [
    "PAPER_SENSING_BOX_M",
    "PerceptionConfig",
    "PerceptionConfigError",
    "SimPerception",
    "TickResult",
    "load_world_obstacles",
    "obstacles_in_box",
    "perturb_obstacle",
    "pose_from_subscriber",
    "world_obstacle_ids",
]

PAPER_SENSING_BOX_M = (20.0, 20.0, 6.0)


class PerceptionConfigError(ValueError):
    """Invalid perception option or world file (names the field, the value and what was expected)."""


def _finite(name: str, v: Any, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
            hi_open: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise PerceptionConfigError(f"{name}: got {v!r}, expected a number") from None
    if not math.isfinite(x):
        raise PerceptionConfigError(f"{name}: got {v!r}, expected a finite number")
    if lo is not None and (x < lo or (lo_open and x <= lo)) or hi is not None and (x > hi or (hi_open and x >= hi)):
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise PerceptionConfigError(f"{name}: got {v!r}, expected a number in {lb}{lo}, {hi}{rb}")
    return x


@dataclass(frozen=True)
class PerceptionConfig:
    """Options of the simulated perception (see the module docstring for their semantics).

    Raises:
        PerceptionConfigError: on construction, naming the bad field, its value and the valid range.
    """

    vehicle: str = "uav1"
    rate_hz: float = 10.0
    sensing_box_m: tuple[float, float, float] = PAPER_SENSING_BOX_M
    translate_std_m: float = 0.0
    inflate_std_m: float = 0.0
    allow_shrink: bool = False
    dropout: float = 0.0
    stamp_lag_s: float = 0.0
    send_delay_s: float = 0.0
    late_share: float = 1.0
    ttl_s: float | None = None
    max_pose_age_s: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        try:
            get_name({"vehicle": self.vehicle}, "vehicle")
        except BusMessageError as exc:
            raise PerceptionConfigError(str(exc)) from None
        _finite("rate_hz", self.rate_hz, 0.0, 100.0, lo_open=True)
        box = self.sensing_box_m
        if not isinstance(box, (tuple, list)) or len(box) != 3:
            raise PerceptionConfigError(f"sensing_box_m: got {box!r}, expected 3 sizes in metres")
        for i, v in enumerate(box):
            _finite(f"sensing_box_m[{i}]", v, 0.0, 1.0e4, lo_open=True)
        object.__setattr__(self, "sensing_box_m", tuple(float(v) for v in box))
        _finite("translate_std_m", self.translate_std_m, 0.0, 10.0)
        _finite("inflate_std_m", self.inflate_std_m, 0.0, 10.0)
        _finite("dropout", self.dropout, 0.0, 1.0, hi_open=True)
        _finite("stamp_lag_s", self.stamp_lag_s, 0.0, 3600.0)
        _finite("send_delay_s", self.send_delay_s, 0.0, 60.0)
        _finite("late_share", self.late_share, 0.0, 1.0)
        if self.ttl_s is not None:
            _finite("ttl_s", self.ttl_s, 0.0, 3600.0, lo_open=True)
        _finite("max_pose_age_s", self.max_pose_age_s, 0.0, 3600.0, lo_open=True)
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise PerceptionConfigError(f"seed: got {self.seed!r}, expected an integer >= 0")

    @property
    def period_s(self) -> float:
        return 1.0 / float(self.rate_hz)

    @property
    def noisy(self) -> bool:
        return self.translate_std_m > 0.0 or self.inflate_std_m > 0.0


# ------------------------------------------------------------------------------------------ world
def _is_bus_id(name: Any) -> bool:
    try:
        get_name({"id": name}, "id", id_like=True)
    except BusMessageError:
        return False
    return True


def world_obstacle_ids(obstacles: Sequence[Polytope]) -> list[str]:
    """Stable ids: the names when all are valid bus ids and unique, else ``obs<index>`` (zero-padded to 2)."""
    names = [o.name for o in obstacles]
    if all(_is_bus_id(n) for n in names) and len(set(names)) == len(names):
        return list(names)
    return [f"obs{j:02d}" for j in range(len(obstacles))]


def load_world_obstacles(path: str | Path) -> list[Polytope]:
    """Obstacles of a ``world.json`` (as written by :func:`sim.flight_io.save_flight`), or of a flight folder
    holding one. Each entry needs ``A`` (m, 3) and ``b`` (m,); ``center`` and ``name`` are optional.

    Raises:
        PerceptionConfigError: missing/unreadable file, bad JSON, or a malformed / invalid obstacle (the
            message names the file, the entry and the problem).
    """
    p = Path(path)
    if p.is_dir():
        p = p / "world.json"
    if not p.is_file():
        raise PerceptionConfigError(f"--world: {str(p)!r} does not exist (expected a world.json or a flight folder)")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PerceptionConfigError(f"--world: cannot read {str(p)!r} as JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("obstacles"), list):
        raise PerceptionConfigError(f"--world: {str(p)!r} has no 'obstacles' list (expected world.json format)")
    out = []
    for j, o in enumerate(data["obstacles"]):
        where = f"{p.name}: obstacles[{j}]"
        if not isinstance(o, dict) or "A" not in o or "b" not in o:
            raise PerceptionConfigError(f"{where}: expected an object with 'A' and 'b'")
        name = o.get("name", "")
        try:
            out.append(Polytope(o["A"], o["b"], center=o.get("center"), name=str(name) if name else ""))
        except (GeometryError, TypeError, ValueError) as exc:
            raise PerceptionConfigError(f"{where}: {exc}") from None
    return out


def obstacles_in_box(aabb_lo: np.ndarray, aabb_hi: np.ndarray, center_enu_m: Any, size_m: Any) -> np.ndarray:
    """Indices (ascending) of the AABBs ``[lo_j, hi_j]`` ((M, 3) each) that intersect the box of size
    ``size_m`` (3,) centred at ``center_enu_m`` (3,); touching counts."""
    c = np.asarray(center_enu_m, dtype=float).reshape(3)
    half = 0.5 * np.asarray(size_m, dtype=float).reshape(3)
    if aabb_lo.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    hit = np.all(aabb_hi >= c - half, axis=1) & np.all(aabb_lo <= c + half, axis=1)
    return np.flatnonzero(hit)


def perturb_obstacle(poly: Polytope, rng: np.random.Generator, *, translate_std_m: float, inflate_std_m: float,
                     allow_shrink: bool = False) -> Polytope:
    """One noisy observation of ``poly`` (see the module docstring). Draws 3 + 1 normals from ``rng``.

    Without ``allow_shrink`` the result contains ``poly`` (``b' >= b`` face by face, same normals).
    """
    t = rng.normal(0.0, translate_std_m, 3) if translate_std_m > 0 else np.zeros(3)
    s = float(rng.normal(0.0, inflate_std_m)) if inflate_std_m > 0 else 0.0
    A, b = poly.A, poly.b
    shift = A @ t
    if allow_shrink:
        _, r = poly.chebyshev_center()
        b_new = b + shift + max(s, -0.5 * r)
    else:
        b_new = b + np.maximum(shift, 0.0) + abs(s)
    return Polytope(A, b_new, center=poly.center + t, name=poly.name)


# ------------------------------------------------------------------------------------------ pose
def pose_from_subscriber(sub: Any, max_age_s: float) -> Callable[[], np.ndarray | None]:
    """A pose function for :class:`SimPerception` from a :class:`sim.truth.TruthSubscriber`: the latest
    position, or None when there is none younger than ``max_age_s`` (monotonic receive age)."""

    def pose() -> np.ndarray | None:
        msg, age = sub.latest_with_age()
        if msg is None or age > max_age_s:
            return None
        return np.asarray(msg.pos_enu_m, dtype=float)

    return pose


# ------------------------------------------------------------------------------------------ the process
@dataclass(frozen=True)
class TickResult:
    """What one tick did: ``outcome`` in ``sent``, ``queued`` (delayed), ``dropped``, ``no_pose``."""

    outcome: str
    seq: int | None = None
    stamp_s: float | None = None
    ids: tuple[str, ...] = ()
    late: bool = False


class SimPerception:
    """Publishes the obstacles inside the sensing box around ``pose()`` (see the module docstring).

    Args:
        obstacles: the true world obstacles (world frame).
        publisher: where snapshots go (its vehicle must be ``config.vehicle``).
        config: options.
        pose: returns the vehicle position (3,) in ENU, or None if unknown / too old.
        offset: the frame the map is published in (default the world frame): returns the rigid map
            ``(R (3, 3), p (3,))`` applied to every published obstacle, ``x -> R x + p`` (world -> that frame;
            e.g. the autopilot's estimate frame: ``R = R_est R_true^T``, ``p = p_est - R p_true`` at the same
            time), or None when unknown (nothing published, counted as ``no_pose``). Which obstacles are sensed
            is still decided by ``pose()`` in the world frame.
        ids: stable ids per obstacle (default :func:`world_obstacle_ids`).
        clock: the stamps' time base (default ``time.time``, the receivers' default).
        limits: bus limits (``max_obstacles`` caps a snapshot; ``max_faces`` is checked at start).

    Raises:
        PerceptionConfigError: bad ids (duplicates / not bus ids), too many faces, vehicle mismatch.
    """

    def __init__(self, obstacles: Sequence[Polytope], publisher: ObstaclePublisher, config: PerceptionConfig,
                 pose: Callable[[], np.ndarray | None], *, ids: Sequence[str] | None = None,
                 offset: Callable[[], tuple[np.ndarray, np.ndarray] | None] | None = None,
                 clock: Callable[[], float] = time.time, limits: BusLimits | None = None) -> None:
        self.obstacles = list(obstacles)
        self.cfg = config
        self.limits = limits or publisher.limits
        if publisher.vehicle != config.vehicle:
            raise PerceptionConfigError(f"publisher.vehicle: got {publisher.vehicle!r}, expected "
                                        f"{config.vehicle!r} (config.vehicle)")
        self.publisher = publisher
        self._pose = pose
        self._offset = offset
        self._clock = clock
        self.ids = list(world_obstacle_ids(self.obstacles) if ids is None else ids)
        if len(self.ids) != len(self.obstacles):
            raise PerceptionConfigError(f"ids: got {len(self.ids)} ids for {len(self.obstacles)} obstacles")
        if len(set(self.ids)) != len(self.ids):
            raise PerceptionConfigError(f"ids: duplicates in {self.ids}, expected unique ids")
        for j, (oid, ob) in enumerate(zip(self.ids, self.obstacles, strict=True)):
            if not _is_bus_id(oid):
                raise PerceptionConfigError(f"ids[{j}]: got {oid!r}, expected 1-64 characters of [A-Za-z0-9_.-]")
            if not isinstance(ob, Polytope):
                raise PerceptionConfigError(f"obstacles[{j}]: got {type(ob).__name__}, expected a Polytope")
            if ob.n_faces > self.limits.max_faces:
                raise PerceptionConfigError(f"obstacles[{j}] ({oid}): {ob.n_faces} faces, expected <= "
                                            f"{self.limits.max_faces} (BusLimits.max_faces)")
        if self.obstacles:
            boxes = [o.aabb() for o in self.obstacles]
            self._lo = np.array([b[0] for b in boxes])
            self._hi = np.array([b[1] for b in boxes])
        else:
            self._lo = self._hi = np.zeros((0, 3))
        ss = np.random.SeedSequence(int(config.seed))
        s_noise, s_drop, s_late = ss.spawn(3)
        self._rng_noise = np.random.default_rng(s_noise)
        self._rng_drop = np.random.default_rng(s_drop)
        self._rng_late = np.random.default_rng(s_late)
        self._seq = 0
        self._queue: list[tuple[float, int, ObstacleSnapshot]] = []
        self._lock = threading.Lock()
        self.n_ticks = 0
        self.n_sent = 0
        self.n_dropped = 0
        self.n_no_pose = 0
        self.n_late = 0
        self.n_capped = 0
        self.n_errors = 0
        self._last_no_pose_log = -1e18

    # -------------------------------------------------------------- pure parts
    def visible(self, pos_enu_m: Any) -> list[int]:
        """World indices of the obstacles sensed from ``pos_enu_m`` (world order; capped nearest-first)."""
        idx = obstacles_in_box(self._lo, self._hi, pos_enu_m, self.cfg.sensing_box_m)
        cap = self.limits.max_obstacles
        if idx.size > cap:
            p = np.asarray(pos_enu_m, float)
            dist = np.linalg.norm(np.maximum(0.0, np.maximum(self._lo[idx] - p, p - self._hi[idx])), axis=1)
            keep = idx[np.argsort(dist, kind="stable")[:cap]]
            self.n_capped += 1
            log.debug("perception: %d obstacles in the box, sending the nearest %d", idx.size, cap)
            idx = np.sort(keep)
        return [int(j) for j in idx]

    def snapshot_at(self, pos_enu_m: Any, stamp_s: float, seq: int,
                    frame_map: tuple[np.ndarray, np.ndarray] | None = None) -> ObstacleSnapshot:
        """The snapshot seen from ``pos_enu_m`` (noise drawn from the noise stream when enabled), every obstacle
        mapped by ``frame_map = (R, p)``, ``x -> R x + p``, when given (world -> the published frame)."""
        cfg = self.cfg
        tracked = []
        for j in self.visible(pos_enu_m):
            poly = self.obstacles[j]
            if frame_map is not None:
                poly = poly.transformed(np.asarray(frame_map[0], float), np.asarray(frame_map[1], float))
            if cfg.noisy:
                poly = perturb_obstacle(poly, self._rng_noise, translate_std_m=cfg.translate_std_m,
                                        inflate_std_m=cfg.inflate_std_m, allow_shrink=cfg.allow_shrink)
            tracked.append(TrackedObstacle(self.ids[j], poly, np.zeros(3), cfg.ttl_s))
        return ObstacleSnapshot(cfg.vehicle, float(stamp_s), int(seq), tuple(tracked), self.publisher.frame)

    # -------------------------------------------------------------- ticking
    def tick(self, now_s: float | None = None, now_mono_s: float | None = None) -> TickResult:
        """One perception cycle: read the pose, build the snapshot, drop / delay / send it."""
        now = self._clock() if now_s is None else float(now_s)
        mono = time.monotonic() if now_mono_s is None else float(now_mono_s)
        self.n_ticks += 1
        cfg = self.cfg
        pos = self._pose()
        off = self._offset() if (pos is not None and self._offset is not None) else None
        if pos is None or (self._offset is not None and off is None):
            self.n_no_pose += 1
            if mono - self._last_no_pose_log > 5.0:
                self._last_no_pose_log = mono
                log.warning("perception: no pose of %r younger than %.2f s; not publishing (%d ticks so far)",
                            cfg.vehicle, cfg.max_pose_age_s, self.n_no_pose)
            return TickResult("no_pose")
        # draw from every stream each tick so each option's sequence is independent of the others
        drop = bool(self._rng_drop.random() < cfg.dropout)
        late = bool(self._rng_late.random() < cfg.late_share) and (cfg.stamp_lag_s > 0 or cfg.send_delay_s > 0)
        seq = self._seq
        self._seq += 1
        stamp = now - (cfg.stamp_lag_s if late else 0.0)
        snap = self.snapshot_at(pos, stamp, seq, off)
        ids = tuple(o.id for o in snap.obstacles)
        if drop:
            self.n_dropped += 1
            return TickResult("dropped", seq, stamp, ids, late)
        if late:
            self.n_late += 1
        if late and cfg.send_delay_s > 0:
            with self._lock:
                heapq.heappush(self._queue, (mono + cfg.send_delay_s, seq, snap))
            return TickResult("queued", seq, stamp, ids, late)
        self._send(snap)
        return TickResult("sent", seq, stamp, ids, late)

    def _send(self, snap: ObstacleSnapshot) -> None:
        try:
            self.publisher.publish_snapshot(snap)
            self.n_sent += 1
        except Exception as exc:  # a closed session at shutdown, a transport error: count, keep going
            self.n_errors += 1
            log.warning("perception: publishing snapshot seq %d failed: %s", snap.seq, exc)

    def flush(self, now_mono_s: float | None = None) -> int:
        """Send the delayed snapshots that are due; returns how many were sent."""
        mono = time.monotonic() if now_mono_s is None else float(now_mono_s)
        n = 0
        while True:
            with self._lock:
                if not self._queue or self._queue[0][0] > mono:
                    break
                _, _, snap = heapq.heappop(self._queue)
            self._send(snap)
            n += 1
        return n

    def next_due_mono(self) -> float | None:
        with self._lock:
            return self._queue[0][0] if self._queue else None

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Tick at ``rate_hz`` (monotonic schedule, no catch-up bursts) and send delayed snapshots on time,
        until ``stop`` is set or ``duration_s`` has passed. Snapshots still delayed at the end are discarded."""
        period = self.cfg.period_s
        t0 = time.monotonic()
        next_tick = t0
        next_report = t0 + 10.0
        while not stop.is_set():
            mono = time.monotonic()
            if duration_s is not None and mono - t0 >= duration_s:
                break
            self.flush(mono)
            if mono >= next_tick:
                try:
                    self.tick(now_mono_s=mono)
                except Exception as exc:  # never die on one bad cycle
                    self.n_errors += 1
                    log.exception("perception: tick failed: %s", exc)
                next_tick += period
                if next_tick < mono - period:  # fell far behind (paused process): skip, do not burst
                    next_tick = mono + period
            if mono >= next_report:
                next_report = mono + 10.0
                log.info("perception: %s", self.counts())
            wake = next_tick
            due = self.next_due_mono()
            if due is not None:
                wake = min(wake, due)
            if duration_s is not None:
                wake = min(wake, t0 + duration_s)
            delay = wake - time.monotonic()
            if delay > 0:
                stop.wait(delay)
        with self._lock:
            n_left = len(self._queue)
            self._queue.clear()
        if n_left:
            log.info("perception: discarded %d delayed snapshot(s) at stop", n_left)

    def counts(self) -> dict[str, Any]:
        """Counters: ticks, sent, dropped, no_pose, late, capped, errors, queued, next_seq."""
        with self._lock:
            queued = len(self._queue)
        return {"ticks": self.n_ticks, "sent": self.n_sent, "dropped": self.n_dropped, "no_pose": self.n_no_pose,
                "late": self.n_late, "capped": self.n_capped, "errors": self.n_errors, "queued": queued,
                "next_seq": self._seq}

    def summary(self) -> dict[str, Any]:
        """JSON-ready counters + configuration."""
        return {"counts": self.counts(), "config": asdict(self.cfg), "n_world_obstacles": len(self.obstacles),
                "ids": list(self.ids)}

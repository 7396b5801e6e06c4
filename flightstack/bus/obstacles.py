"""The obstacle map on the vehicle and the Zenoh publisher/subscriber that feed it.

Perception side::

    pub = ObstaclePublisher(session, "uav1")
    pub.publish([Polytope.box(...), ...], stamp_s=time.time(), ids=["a", ...])

Onboard side::

    omap = ObstacleMap("uav1")
    sub = ObstacleSubscriber(session, "uav1", omap)   # feeds omap from the Zenoh callback thread
    if omap.is_stale(1.0): ...                         # no accepted snapshot within 1 s
    polys = omap.polytopes()                           # list[Polytope] at the current time
    pred = omap.predict(t0_s, dt_s=0.1, n_steps=20)    # per-step C_j, d_j for moving obstacles

A rejected message never replaces the last good snapshot; it is counted per reason and logged.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from flightstack.bus.schema import (
    ObstacleSnapshot,
    TrackedObstacle,
    decode_obstacles,
    encode_obstacles,
    key_for,
    vehicle_from_key,
)
from flightstack.bus.session import sample_encoding
from flightstack.bus.stats import MessageStats
from flightstack.bus.validate import BusLimits, BusMessageError, check_encoding, get_name
from flightstack.geometry import Polytope

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictedObstacles:
    """Obstacles at ``t_s[k] = t0_s + k dt_s`` for ``k = 0..T-1`` under constant velocity.

    ``C (M, F, 3)`` (unit face normals; translation does not change them), ``d (T, M, F)`` (the
    time-varying offsets ``d_j(t) = d_j + C_j v_j (t - stamp)``), ``center (T, M, 3)``. Polytopes with
    fewer than ``F`` faces are padded by repeating their last face (no change to the set).
    """

    ids: tuple[str, ...]
    t_s: np.ndarray
    C: np.ndarray
    d: np.ndarray
    center: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.t_s.shape[0])

    def polytopes(self, k: int) -> list[Polytope]:
        """The obstacles at step ``k`` as Polytopes (names = ids)."""
        out = []
        for j, oid in enumerate(self.ids):
            out.append(Polytope(self.C[j], self.d[k, j], center=self.center[k, j], name=oid))
        return out


class ObstacleMap:
    """Thread-safe store of the latest accepted obstacle snapshot.

    Args:
        vehicle: only accept snapshots for this vehicle (None: any).
        limits: validation bounds.
        clock: the time base of message stamps (default ``time.time``; a simulation passes its clock).
        monotonic: clock for the snapshot age (default ``time.monotonic``).
        check_stamps: reject stamps from the future / far past relative to ``clock()``.
    """

    def __init__(self, vehicle: str | None = None, *, limits: BusLimits | None = None,
                 clock: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic,
                 check_stamps: bool = True) -> None:
        self.vehicle = vehicle
        self.limits = limits or BusLimits()
        self._clock = clock
        self._mono = monotonic
        self._check_stamps = check_stamps
        self._lock = threading.Lock()
        self._snapshot: ObstacleSnapshot | None = None
        self._received_mono: float | None = None
        self.stats = MessageStats(f"ObstacleMap[{vehicle or '*'}]", monotonic=monotonic)

    # ------------------------------------------------------------ input
    def ingest(self, payload: bytes | str, *, encoding: str | None = None, key: str = "") -> ObstacleSnapshot | None:
        """Validate and store a raw message; returns the snapshot, or None if rejected. Never raises."""
        try:
            check_encoding(encoding)
            now = self._clock() if self._check_stamps else None
            snap = decode_obstacles(payload, limits=self.limits, now_s=now, vehicle=self.vehicle)
            self._store(snap)
        except BusMessageError as err:
            self.stats.rejected(err, key)
            return None
        self.stats.accepted()
        return snap

    def update(self, snapshot: ObstacleSnapshot, key: str = "") -> bool:
        """Store an already-decoded snapshot (same vehicle/order checks); False if rejected."""
        try:
            if self.vehicle is not None and snapshot.vehicle != self.vehicle:
                raise BusMessageError("vehicle", "vehicle", snapshot.vehicle, repr(self.vehicle))
            self._store(snapshot)
        except BusMessageError as err:
            self.stats.rejected(err, key)
            return False
        self.stats.accepted()
        return True

    def _store(self, snap: ObstacleSnapshot) -> None:
        with self._lock:
            last = self._snapshot
            if last is not None and snap.stamp_s < last.stamp_s:
                raise BusMessageError("out_of_order", "stamp_s", snap.stamp_s,
                                      f">= the last accepted stamp {last.stamp_s}")
            self._snapshot = snap
            self._received_mono = self._mono()

    def clear(self) -> None:
        """Forget the current snapshot (counters are kept)."""
        with self._lock:
            self._snapshot = None
            self._received_mono = None

    # ------------------------------------------------------------ queries
    @property
    def snapshot(self) -> ObstacleSnapshot | None:
        """The latest accepted snapshot (None before the first)."""
        with self._lock:
            return self._snapshot

    def age_s(self) -> float:
        """Seconds (monotonic) since the latest accepted snapshot arrived; inf if none."""
        with self._lock:
            if self._received_mono is None:
                return float("inf")
            return self._mono() - self._received_mono

    def is_stale(self, max_age_s: float) -> bool:
        """True if no snapshot was accepted within ``max_age_s`` (or ever)."""
        return self.age_s() > max_age_s

    def counts(self) -> dict[str, object]:
        """``{"accepted": n, "rejected": n, "rejected_by_reason": {reason: n}}``."""
        return self.stats.counts()

    def obstacles(self, t_s: float | None = None) -> list[TrackedObstacle]:
        """Obstacles of the latest snapshot still alive at ``t_s`` (default ``clock()``): TTL-filtered."""
        snap = self.snapshot
        if snap is None:
            return []
        t = self._clock() if t_s is None else t_s
        return [o for o in snap.obstacles if o.ttl_s is None or t <= snap.stamp_s + o.ttl_s]

    def polytopes(self, t_s: float | None = None) -> list[Polytope]:
        """Obstacle polytopes at ``t_s`` (default ``clock()``): moving ones translated to ``t_s``."""
        snap = self.snapshot
        if snap is None:
            return []
        t = self._clock() if t_s is None else t_s
        return [o.at(t - snap.stamp_s) for o in self.obstacles(t)]

    def predict(self, t0_s: float | None, dt_s: float, n_steps: int) -> PredictedObstacles:
        """Per-step obstacles at ``t0_s + k dt_s``, ``k = 0..n_steps-1`` (constant velocity).

        Obstacles whose TTL has expired at ``t0_s`` are dropped; those expiring later in the horizon are
        kept for the whole horizon (conservative).
        """
        if n_steps < 1 or not dt_s > 0:
            raise ValueError(f"predict: got n_steps={n_steps}, dt_s={dt_s}; expected n_steps >= 1, dt_s > 0")
        snap = self.snapshot
        t0 = self._clock() if t0_s is None else float(t0_s)
        t = t0 + dt_s * np.arange(n_steps)
        obs = self.obstacles(t0)
        if snap is None or not obs:
            return PredictedObstacles((), t, np.zeros((0, 0, 3)), np.zeros((n_steps, 0, 0)),
                                      np.zeros((n_steps, 0, 3)))
        F = max(o.polytope.n_faces for o in obs)
        M = len(obs)
        C = np.empty((M, F, 3))
        d0 = np.empty((M, F))
        c0 = np.empty((M, 3))
        V = np.empty((M, 3))
        for j, o in enumerate(obs):
            A, b = o.polytope.A, o.polytope.b
            pad = F - A.shape[0]
            C[j] = np.vstack([A, np.repeat(A[-1:], pad, axis=0)]) if pad else A
            d0[j] = np.concatenate([b, np.repeat(b[-1:], pad)]) if pad else b
            c0[j] = o.polytope.center
            V[j] = o.velocity_enu_mps
        tau = t - snap.stamp_s  # (T,)
        shift = tau[:, None, None] * V[None, :, :]  # (T, M, 3)
        d = d0[None] + np.einsum("mfk,tmk->tmf", C, shift)
        center = c0[None] + shift
        return PredictedObstacles(tuple(o.id for o in obs), t, C, d, center)


def _as_tracked(items: Sequence[Polytope | TrackedObstacle], ids: Sequence[str] | None,
                velocities_enu_mps: Any, ttl_s: float | Sequence[float | None] | None) -> list[TrackedObstacle]:
    n = len(items)
    if ids is not None and len(ids) != n:
        raise ValueError(f"ids: got {len(ids)} ids for {n} obstacles, expected one per obstacle")
    vel = None
    if velocities_enu_mps is not None:
        vel = np.asarray(velocities_enu_mps, dtype=float).reshape(-1, 3)
        if vel.shape[0] != n:
            raise ValueError(f"velocities_enu_mps: got shape {vel.shape}, expected ({n}, 3)")
    ttls: list[float | None]
    if ttl_s is None or isinstance(ttl_s, (int, float)):
        ttls = [ttl_s] * n
    else:
        ttls = list(ttl_s)
        if len(ttls) != n:
            raise ValueError(f"ttl_s: got {len(ttls)} values for {n} obstacles, expected one per obstacle")
    out = []
    for i, item in enumerate(items):
        if isinstance(item, TrackedObstacle):
            oid = item.id if ids is None else ids[i]
            poly, v, ttl = item.polytope, item.velocity_enu_mps, item.ttl_s
        elif isinstance(item, Polytope):
            oid = ids[i] if ids is not None else (item.name or f"obstacle-{i}")
            poly, v, ttl = item, np.zeros(3), None
        else:
            raise TypeError(f"obstacles[{i}]: got {type(item).__name__}, expected Polytope or TrackedObstacle")
        if vel is not None:
            v = vel[i]
        if ttls[i] is not None:
            ttl = float(ttls[i])
        out.append(TrackedObstacle(oid, poly, np.asarray(v, float), ttl))
    return out


def _check_outgoing(tracked: list[TrackedObstacle], limits: BusLimits) -> None:
    """Catch what receivers would reject (ids, duplicates, counts, faces) at the sender, as BusMessageError."""
    if len(tracked) > limits.max_obstacles:
        raise BusMessageError("too_many_obstacles", "obstacles", len(tracked), f"<= {limits.max_obstacles}")
    seen: set[str] = set()
    for i, ob in enumerate(tracked):
        get_name({"id": ob.id}, "id", f"obstacles[{i}].", id_like=True)
        if ob.id in seen:
            raise BusMessageError("duplicate_id", f"obstacles[{i}].id", ob.id,
                                  "unique ids (pass ids=... or give the polytopes distinct names)")
        seen.add(ob.id)
        if ob.polytope.n_faces > limits.max_faces:
            raise BusMessageError("too_many_faces", f"obstacles[{i}].A", ob.polytope.n_faces,
                                  f"<= {limits.max_faces}")


class ObstaclePublisher:
    """Publishes full obstacle snapshots on ``flightstack/<vehicle>/obstacles`` (application/json)."""

    def __init__(self, session: Any, vehicle: str, *, frame: str = "enu", limits: BusLimits | None = None) -> None:
        self.vehicle = vehicle
        self.limits = limits or BusLimits()
        self.key = key_for(vehicle, "obstacles")
        self.frame = frame
        self.seq = 0
        self._pub = session.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_JSON)

    def publish(self, obstacles: Sequence[Polytope | TrackedObstacle], stamp_s: float, *,
                ids: Sequence[str] | None = None, velocities_enu_mps: Any = None,
                ttl_s: float | Sequence[float | None] | None = None) -> int:
        """Publish one snapshot; returns its sequence number.

        Args:
            obstacles: world-frame polytopes (their pose at ``stamp_s``) or TrackedObstacles.
            stamp_s: snapshot time on the receivers' clock.
            ids: one id per obstacle (default: the polytope's name, else ``obstacle-<i>``).
            velocities_enu_mps: (M, 3) constant velocities (default zero / the TrackedObstacle's).
            ttl_s: seconds each obstacle stays valid after ``stamp_s`` (one value or one per obstacle).

        Raises:
            BusMessageError: what every receiver would reject anyway (bad or duplicate ids, more than
                ``limits.max_obstacles`` obstacles or ``limits.max_faces`` faces).
            ValueError / TypeError: lengths of ``ids`` / ``velocities_enu_mps`` / ``ttl_s`` or item types.
        """
        tracked = _as_tracked(list(obstacles), ids, velocities_enu_mps, ttl_s)
        _check_outgoing(tracked, self.limits)
        snap = ObstacleSnapshot(self.vehicle, float(stamp_s), self.seq, tuple(tracked), self.frame)
        self.publish_snapshot(snap)
        return snap.seq

    def publish_snapshot(self, snapshot: ObstacleSnapshot) -> None:
        self._pub.put(encode_obstacles(snapshot))
        self.seq = snapshot.seq + 1

    def publish_raw(self, payload: bytes | str) -> None:
        """Put a payload as-is (tests and tools; receivers validate it)."""
        self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> ObstaclePublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ObstacleSubscriber:
    """Feeds an :class:`ObstacleMap` from ``flightstack/<vehicle>/obstacles`` (Zenoh callback thread)."""

    def __init__(self, session: Any, vehicle: str, obstacle_map: ObstacleMap | None = None,
                 on_update: Callable[[ObstacleSnapshot], None] | None = None) -> None:
        self.vehicle = vehicle
        self.key = key_for(vehicle, "obstacles")
        self.map = obstacle_map if obstacle_map is not None else ObstacleMap(vehicle)
        self._on_update = on_update
        self._sub = session.declare_subscriber(self.key, self._callback)

    def _callback(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            if vehicle_from_key(key) != self.vehicle:
                self.map.stats.rejected(BusMessageError("vehicle", "key", key, f"vehicle {self.vehicle!r}"), key)
                return
            snap = self.map.ingest(sample.payload.to_bytes(), encoding=sample_encoding(sample), key=key)
            if snap is not None and self._on_update is not None:
                self._on_update(snap)
        except Exception:  # never let an exception escape into the Zenoh runtime
            log.exception("ObstacleSubscriber: unexpected error handling a sample on %r", key)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> ObstacleSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

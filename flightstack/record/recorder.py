"""Flight recording to Rerun (.rrd file by default, optional live viewer).

Entities (design.md section 6), all in the ENU world::

    world                      ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/obstacles/<id>       Mesh3D of each obstacle polytope (convex hull of its vertices)
    world/vehicle              Transform3D (translation, quaternion xyzw) of the body (FLU)
    world/vehicle/parts/<name> Mesh3D of each robot part in the body frame (static)
    world/reference            LineStrips3D (static, or per step)
    world/plan                 LineStrips3D of the planned positions, per MPC step
    world/trail                LineStrips3D of the last ``trail_length`` flown positions (points at least
                               ``trail_spacing_m`` apart, re-logged at most every ``trail_period_s``)
    metrics/...                Scalars: solve_time_s/<phase>, admm/iterations, admm/residual/<name>,
                               admm/n_lcps, safety/min_alpha, safety/deadline_misses,
                               safety/setpoint_gap_s, recorder/log_time_s (anything else via log_scalar)
    events                     TextLog: mode changes, failsafes, rejected bus messages

Timeline ``flight_time`` (a duration, seconds since the start of the flight).

Recording never blocks or crashes the control loop: by default the Rerun calls run on a worker thread
fed by a bounded queue (a full queue drops the item and counts it); any failure of the sink (unwritable
path, full disk) is logged once as a warning and recording stops, the flight goes on.

Rerun versions: written against rerun-sdk 0.41 (checked here) and kept to APIs that predate 0.39
(JetPack 6; not checked on 0.39 itself): ``RecordingStream(app_id, recording_id=)``,
``.save(path, default_blueprint=)``, ``.connect_grpc(url, default_blueprint=)``, ``.spawn()``,
``.set_time(name, duration=)``, ``.flush(timeout_sec=)``, ``Scalars``, ``TextLog``, ``Mesh3D``,
``Transform3D``, ``LineStrips3D``, ``Clear``, ``ViewCoordinates`` and ``rerun.blueprint``. Reading
``.rrd`` back with ``rerun.chunk.RrdReader`` is 0.41 and used by the tests only.
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
import queue
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from flightstack.record.blueprint import default_blueprint
from flightstack.record.meshes import MeshError, polytope_mesh

log = logging.getLogger(__name__)

TIMELINE = "flight_time"
MAX_FLUSH_TIMEOUTS = 3  # consecutive flush timeouts before a stream counts as failed
SYNC_CHECK_TIMEOUT_S = 0.5  # background=False: the periodic sink check may block the caller this long
_STOP = object()
_FLUSH = object()

_LEVELS = {
    "TRACE": rr.TextLogLevel.TRACE, "DEBUG": rr.TextLogLevel.DEBUG, "INFO": rr.TextLogLevel.INFO,
    "WARN": rr.TextLogLevel.WARN, "WARNING": rr.TextLogLevel.WARN, "ERROR": rr.TextLogLevel.ERROR,
    "CRITICAL": rr.TextLogLevel.CRITICAL,
}

OBSTACLE_COLOR = (200, 80, 60, 160)
PART_COLOR = (60, 120, 220, 255)
PLAN_COLOR = (40, 200, 80)
REFERENCE_COLOR = (160, 160, 160)
TRAIL_COLOR = (240, 200, 40)


def quat_wxyz_to_xyzw(q_wxyz: Sequence[float]) -> list[float]:
    """Our (w, x, y, z) to Rerun's (x, y, z, w)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    return [x, y, z, w]


def _entity_name(name: str) -> str:
    """Make an id safe as one Rerun entity-path part."""
    safe = "".join(ch if (ch.isalnum() or ch in "_-.") else "_" for ch in str(name))
    return safe or "_"


def _shape_key(poly: Any, color: Sequence[int]) -> bytes:
    """Identifies an obstacle's drawn shape (H-rep arrays + colour) to skip re-logging unchanged meshes."""
    A = np.ascontiguousarray(getattr(poly, "A", np.empty(0)), dtype=np.float64)
    b = np.ascontiguousarray(getattr(poly, "b", np.empty(0)), dtype=np.float64)
    return A.tobytes() + b.tobytes() + bytes(int(c) & 0xFF for c in color)


class _Stream:
    """One Rerun recording stream (file or viewer) and its health."""

    def __init__(self, kind: str, rec: Any) -> None:
        self.kind = kind
        self.rec = rec
        self.ok = True
        self.error: str | None = None
        self.n_timeouts = 0


class FlightRecorder:
    """Logs one flight to Rerun.

    Args:
        path: ``.rrd`` file to write. ``None``: ``flightstack-<UTC time>.rrd`` in the working directory,
            unless ``spawn`` or ``connect_url`` is given (then only streaming).
        spawn: start a local viewer and stream to it (needs a display).
        connect_url: stream to a running viewer / server, e.g. ``rerun+http://127.0.0.1:9876/proxy``.
        application_id, recording_id: Rerun store identity (the file and the viewer stream share them).
        blueprint: send :func:`default_blueprint` as the default layout.
        background: run the Rerun calls on a worker thread (default). ``False`` runs them in the caller's
            thread (lockstep simulation, tests) and flushes there once per ``check_period_s`` (up to
            ``SYNC_CHECK_TIMEOUT_S``) to detect a failed sink.
        queue_size: bound of the worker queue (items beyond it are dropped and counted).
        trail_length: positions kept in ``world/trail``.
        trail_spacing_m: a new trail point only after moving this far (bounds the file size).
        trail_period_s: flight time between two logs of the trail strip.
        check_period_s: how often the worker flushes to detect a failed sink.

    The file and the viewer are separate Rerun streams with the same recording id, so a viewer that is
    not there (or goes away) never stops the file. Connecting to an unreachable viewer blocks for about
    5 s inside rerun; with ``background=True`` that happens on the worker thread.
    Attributes: ``ok`` (the file, or the only stream, is being written), ``error`` (why not),
    ``stream_ok`` / ``stream_error`` (the viewer stream), ``n_dropped``.
    """

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        spawn: bool = False,
        connect_url: str | None = None,
        application_id: str = "flightstack",
        recording_id: str | None = None,
        blueprint: bool = True,
        background: bool = True,
        queue_size: int = 1024,
        trail_length: int = 600,
        trail_spacing_m: float = 0.05,
        trail_period_s: float = 0.5,
        check_period_s: float = 1.0,
    ) -> None:
        if path is None and not spawn and connect_url is None:
            path = Path.cwd() / f"flightstack-{_dt.datetime.now(_dt.timezone.utc):%Y%m%d-%H%M%S}.rrd"
        self.path = None if path is None else Path(path)
        self.n_dropped = 0
        self.n_calls = 0
        self._call_time_s = 0.0
        self._call_max_s = 0.0
        self._work_time_s = 0.0
        self._work_max_s = 0.0
        self._n_work = 0
        self._stats_lock = threading.Lock()
        self._trail: deque[tuple[float, float, float]] = deque(maxlen=max(2, int(trail_length)))
        self._trail_spacing_m = float(trail_spacing_m)
        self._trail_period_s = float(trail_period_s)
        self._trail_logged_t: float | None = None
        self._obstacle_keys: dict[str, bytes] = {}  # per-step obstacles last logged: name -> shape key
        self._mesh_cache: dict[int, Any] = {}
        self._check_period_s = check_period_s
        self._last_check = time.monotonic()
        self._closed = False
        self._blueprint = default_blueprint() if blueprint else None
        self.recording_id = recording_id or f"flight-{uuid.uuid4().hex[:12]}"
        self._file: _Stream | None = None
        self._view: _Stream | None = None
        if self.path is not None:
            self._file = _Stream("file", rr.RecordingStream(application_id, recording_id=self.recording_id))
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._file.rec.save(str(self.path), default_blueprint=self._blueprint)
            except Exception as exc:  # unwritable path, full disk: warn, never crash
                self._fail(self._file, f"cannot open {self.path} ({exc})")
        if spawn or connect_url is not None:
            self._view = _Stream("viewer", rr.RecordingStream(application_id, recording_id=self.recording_id))
        self._queue: queue.Queue[Any] | None = None
        self._worker: threading.Thread | None = None
        if background and self._streams():
            self._queue = queue.Queue(maxsize=max(1, int(queue_size)))
            self._worker = threading.Thread(target=self._run_worker, args=(spawn, connect_url),
                                            name="FlightRecorder", daemon=True)
            self._worker.start()
        elif self._view is not None:
            self._connect_viewer(spawn, connect_url)
        self._submit(None, self._do_world)

    # ------------------------------------------------------------ sinks and failures
    @property
    def ok(self) -> bool:
        """The primary sink (the file if any, else the viewer stream) is healthy."""
        main = self._file or self._view
        return bool(main is not None and main.ok)

    @property
    def error(self) -> str | None:
        main = self._file or self._view
        return None if main is None else main.error

    @property
    def stream_ok(self) -> bool | None:
        """Health of the viewer stream (None when not streaming)."""
        return None if self._view is None else self._view.ok

    @property
    def stream_error(self) -> str | None:
        return None if self._view is None else self._view.error

    def _streams(self) -> list[_Stream]:
        return [s for s in (self._file, self._view) if s is not None and s.ok]

    def _connect_viewer(self, spawn: bool, connect_url: str | None) -> None:
        assert self._view is not None
        try:
            if spawn:
                self._view.rec.spawn(default_blueprint=self._blueprint)
            else:
                self._view.rec.connect_grpc(connect_url, default_blueprint=self._blueprint)
        except Exception as exc:
            self._fail(self._view, f"cannot connect to the viewer ({exc})")

    def _fail(self, stream: _Stream, why: str) -> None:
        if stream.ok:
            stream.ok = False
            stream.error = why
            where = self.path if stream.kind == "file" else "the viewer"
            log.warning("FlightRecorder: recording to %s stopped: %s (the flight continues)", where, why)

    # ------------------------------------------------------------ dispatch
    def _submit(self, t_s: float | None, fn: Callable[..., list], *args: Any) -> None:
        t0 = time.perf_counter()
        if not self._closed and self._streams():
            if self._queue is not None:
                try:
                    self._queue.put_nowait((t_s, fn, args))
                except queue.Full:
                    self.n_dropped += 1
                    if self.n_dropped == 1:
                        log.warning("FlightRecorder: queue full, dropping log items (counted in n_dropped)")
            else:
                self._execute(t_s, fn, args)
                if time.monotonic() - self._last_check > self._check_period_s:
                    self._last_check = time.monotonic()
                    self._check_sinks(SYNC_CHECK_TIMEOUT_S)
        dt = time.perf_counter() - t0
        with self._stats_lock:
            self.n_calls += 1
            self._call_time_s += dt
            self._call_max_s = max(self._call_max_s, dt)

    def _execute(self, t_s: float | None, fn: Callable[..., list], args: tuple) -> None:
        """Build the log operations once, write them to every healthy stream."""
        t0 = time.perf_counter()
        streams = self._streams()
        if streams:
            try:
                ops = fn(*args)
            except Exception as exc:
                log.warning("FlightRecorder: %s failed: %s", getattr(fn, "__name__", fn), exc)
                ops = []
            for s in streams:
                try:
                    if t_s is not None:
                        s.rec.set_time(TIMELINE, duration=float(t_s))
                    for entity, data, static in ops:
                        s.rec.log(entity, data, static=static)
                except Exception as exc:
                    log.warning("FlightRecorder: logging %s to the %s failed: %s",
                                getattr(fn, "__name__", fn), s.kind, exc)
        dt = time.perf_counter() - t0
        with self._stats_lock:
            self._n_work += 1
            self._work_time_s += dt
            self._work_max_s = max(self._work_max_s, dt)

    def _check_sinks(self, timeout_s: float) -> bool:
        """Flush every healthy stream; a sink error marks it failed. A flush that merely times out (slow
        disk or viewer) is only a failure after ``MAX_FLUSH_TIMEOUTS`` in a row. True if all flushed."""
        all_ok = True
        for s in self._streams():
            try:
                s.rec.flush(timeout_sec=timeout_s)
                s.n_timeouts = 0
            except Exception as exc:  # e.g. "File-writer thread shut down prematurely" on ENOSPC/EFBIG
                all_ok = False
                if timeout_s > 0 and "timed out" in str(exc).lower():
                    s.n_timeouts += 1
                    log.debug("FlightRecorder: %s flush timed out (%d in a row)", s.kind, s.n_timeouts)
                    if s.n_timeouts < MAX_FLUSH_TIMEOUTS:
                        continue
                self._fail(s, f"write failed ({exc})")
        return all_ok

    def _run_worker(self, spawn: bool, connect_url: str | None) -> None:
        assert self._queue is not None
        if self._view is not None:
            self._connect_viewer(spawn, connect_url)
        last_check = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=self._check_period_s)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None and item[0] is _FLUSH:
                item[1].set()
                continue
            if item is not None:
                self._execute(*item)
            if time.monotonic() - last_check >= self._check_period_s:
                last_check = time.monotonic()
                self._check_sinks(5.0)

    # ------------------------------------------------------------ public logging API
    def log_world(self) -> None:
        """(Re)log the static world frame (done on construction)."""
        self._submit(None, self._do_world)

    def _do_world(self) -> list[tuple[str, Any, bool]]:
        return [("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, True)]

    def log_obstacles(self, obstacles: Sequence[Any] | Mapping[str, Any], t_s: float | None = None, *,
                      ids: Sequence[str] | None = None, color: Sequence[int] = OBSTACLE_COLOR) -> None:
        """Obstacle polytopes as meshes at ``world/obstacles/<id>``.

        ``obstacles``: Polytopes (ids from ``ids``, else the polytope name, else ``obstacle-<i>``), a
        mapping id -> Polytope, or TrackedObstacles. Static when ``t_s`` is None, otherwise the map at
        ``t_s``: obstacles no longer present are cleared, unchanged ones (same A, b) are not re-logged.
        """
        if isinstance(obstacles, Mapping):
            items = list(obstacles.items())
        else:
            items = []
            for i, ob in enumerate(obstacles):
                poly = getattr(ob, "polytope", ob)
                oid = ids[i] if ids is not None else (getattr(ob, "id", "") or getattr(poly, "name", "")
                                                      or f"obstacle-{i}")
                items.append((oid, poly))
        self._submit(t_s, self._do_obstacles, items, t_s is None, tuple(color))

    def _mesh(self, poly: Any) -> Any:
        key = id(poly)
        hit = self._mesh_cache.get(key)
        if hit is not None and hit[0] is poly:
            return hit[1]
        mesh = polytope_mesh(poly)
        if len(self._mesh_cache) > 4096:
            self._mesh_cache.clear()
        self._mesh_cache[key] = (poly, mesh)
        return mesh

    def _do_obstacles(self, items: list[tuple[str, Any]], static: bool,
                      color: tuple[int, ...]) -> list[tuple[str, Any, bool]]:
        ops: list[tuple[str, Any, bool]] = []
        now: dict[str, bytes] = {}
        for oid, poly in items:
            name = _entity_name(oid)
            shape_key = _shape_key(poly, color)
            if not static and self._obstacle_keys.get(name) == shape_key:
                now[name] = shape_key  # unchanged since the last step: the viewer keeps showing it
                continue
            try:
                mesh = self._mesh(poly)
            except MeshError as exc:
                log.warning("FlightRecorder: obstacle %r not drawable: %s", oid, exc)
                continue
            now[name] = shape_key
            ops.append((f"world/obstacles/{name}",
                        rr.Mesh3D(vertex_positions=mesh.positions, triangle_indices=mesh.triangles,
                                  vertex_normals=mesh.normals, albedo_factor=color), static))
        if not static:
            for gone in sorted(set(self._obstacle_keys) - set(now)):
                ops.append((f"world/obstacles/{gone}", rr.Clear(recursive=True), False))
            self._obstacle_keys = now
        return ops

    def log_robot_parts(self, parts: Sequence[Any], names: Sequence[str] | None = None, *,
                        color: Sequence[int] = PART_COLOR) -> None:
        """Robot part polytopes (body frame) as static meshes at ``world/vehicle/parts/<name>``."""
        items = [((names[i] if names is not None else (getattr(p, "name", "") or f"part-{i}")), p)
                 for i, p in enumerate(parts)]
        self._submit(None, self._do_parts, items, tuple(color))

    def _do_parts(self, items: list[tuple[str, Any]], color: tuple[int, ...]) -> list[tuple[str, Any, bool]]:
        ops = []
        for name, poly in items:
            mesh = polytope_mesh(poly)
            ops.append((f"world/vehicle/parts/{_entity_name(name)}",
                        rr.Mesh3D(vertex_positions=mesh.positions, triangle_indices=mesh.triangles,
                                  vertex_normals=mesh.normals, albedo_factor=color), True))
        return ops

    def log_vehicle(self, t_s: float, pos_enu_m: Sequence[float], quat_wxyz: Sequence[float], *,
                    trail: bool = True) -> None:
        """Body pose at ``world/vehicle`` (quaternion given as w, x, y, z); appends to the trail."""
        p = [float(v) for v in pos_enu_m]
        q = quat_wxyz_to_xyzw(quat_wxyz)
        self._submit(t_s, self._do_vehicle, p, q, trail, float(t_s))

    def _do_vehicle(self, p: list[float], q_xyzw: list[float], trail: bool,
                    t_s: float) -> list[tuple[str, Any, bool]]:
        ops: list[tuple[str, Any, bool]] = [
            ("world/vehicle", rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=q_xyzw)), False)]
        if trail and all(math.isfinite(v) for v in p):
            last = self._trail[-1] if self._trail else None
            if last is None or math.dist(last, p) >= self._trail_spacing_m:
                self._trail.append((p[0], p[1], p[2]))
            due = self._trail_logged_t is None or t_s - self._trail_logged_t >= self._trail_period_s \
                or t_s < self._trail_logged_t
            if due and len(self._trail) >= 2:
                self._trail_logged_t = t_s
                ops.append(("world/trail", rr.LineStrips3D([np.array(self._trail)], colors=[TRAIL_COLOR]), False))
        return ops

    def log_reference(self, pos_enu_m: Any, t_s: float | None = None) -> None:
        """Reference path ``(K, 3)`` at ``world/reference`` (static when ``t_s`` is None)."""
        pts = np.array(pos_enu_m, dtype=np.float32).reshape(-1, 3)
        self._submit(t_s, self._do_strip, "world/reference", pts, REFERENCE_COLOR, t_s is None)

    def log_plan(self, t_s: float, plan: Any) -> None:
        """Planned positions at ``world/plan``: a Plan (``.states (T+1, 9)``) or positions ``(K, 3+)``."""
        states = getattr(plan, "states", plan)
        pts = np.array(states, dtype=np.float32)
        pts = pts.reshape(-1, pts.shape[-1])[:, :3]
        self._submit(t_s, self._do_strip, "world/plan", pts, PLAN_COLOR, False)

    def _do_strip(self, entity: str, pts: np.ndarray, color: tuple[int, ...],
                  static: bool) -> list[tuple[str, Any, bool]]:
        return [(entity, rr.LineStrips3D([pts], colors=[color]), static)]

    def log_scalar(self, t_s: float, name: str, value: float) -> None:
        """One scalar at ``metrics/<name>``."""
        self._submit(t_s, self._do_scalars, {name: float(value)})

    def log_metrics(self, t_s: float, plan: Any = None, *, deadline_misses: int | None = None,
                    setpoint_gap_s: float | None = None, extra: Mapping[str, float] | None = None) -> None:
        """Per-step metrics: from a Plan (``timings_s``, ``iterations``, ``residuals``, ``n_lcps``,
        ``min_alpha``), deadline misses (cumulative count), setpoint gap and any ``extra`` name -> value."""
        vals: dict[str, float] = {}
        if plan is not None:
            for phase, v in dict(getattr(plan, "timings_s", {}) or {}).items():
                vals[f"solve_time_s/{phase}"] = float(v)
            if hasattr(plan, "iterations"):
                vals["admm/iterations"] = float(plan.iterations)
            for name, v in dict(getattr(plan, "residuals", {}) or {}).items():
                vals[f"admm/residual/{name}"] = float(v)
            if hasattr(plan, "n_lcps"):
                vals["admm/n_lcps"] = float(plan.n_lcps)
            ma = float(getattr(plan, "min_alpha", math.inf))
            if math.isfinite(ma):
                vals["safety/min_alpha"] = ma
        if deadline_misses is not None:
            vals["safety/deadline_misses"] = float(deadline_misses)
        if setpoint_gap_s is not None:
            vals["safety/setpoint_gap_s"] = float(setpoint_gap_s)
        for name, v in (extra or {}).items():
            vals[name] = float(v)
        self._submit(t_s, self._do_scalars, vals)

    def _do_scalars(self, vals: dict[str, float]) -> list[tuple[str, Any, bool]]:
        return [(f"metrics/{name}", rr.Scalars(v), False) for name, v in vals.items()]

    def log_event(self, t_s: float | None, text: str, level: str = "INFO") -> None:
        """A text event at ``events`` (mode change, failsafe, rejected message, ...)."""
        lvl = _LEVELS.get(str(level).upper(), rr.TextLogLevel.INFO)
        self._submit(t_s, self._do_event, str(text), lvl)

    def _do_event(self, text: str, level: Any) -> list[tuple[str, Any, bool]]:
        return [("events", rr.TextLog(text, level=level), False)]

    def log_rejections(self, t_s: float | None, rejections: Iterable[Any]) -> None:
        """Bus rejections (``flightstack.bus.stats.Rejection``) as WARN events."""
        for r in rejections:
            self.log_event(t_s, f"rejected message on {r.key!r}: {r.message}", "WARN")

    def log_step(self, t_s: float, *, pos_enu_m: Sequence[float] | None = None,
                 quat_wxyz: Sequence[float] | None = None, plan: Any = None, deadline_misses: int | None = None,
                 setpoint_gap_s: float | None = None) -> None:
        """One MPC cycle: vehicle pose + trail, plan, metrics and the recorder's own log time."""
        if pos_enu_m is not None and quat_wxyz is not None:
            self.log_vehicle(t_s, pos_enu_m, quat_wxyz)
        if plan is not None:
            self.log_plan(t_s, plan)
        mean = self.timing_stats()["mean_s"]
        self.log_metrics(t_s, plan, deadline_misses=deadline_misses, setpoint_gap_s=setpoint_gap_s,
                         extra={"recorder/log_time_s": mean})

    # ------------------------------------------------------------ cost, flush, close
    def timing_stats(self) -> dict[str, float]:
        """Cost of recording: ``calls``, ``mean_s``/``max_s`` per public call in the caller's thread,
        ``work_mean_s``/``work_max_s`` per item in the Rerun thread, ``dropped`` items."""
        with self._stats_lock:
            n, nw = self.n_calls, self._n_work
            return {
                "calls": float(n),
                "mean_s": self._call_time_s / n if n else 0.0,
                "max_s": self._call_max_s,
                "work_items": float(nw),
                "work_mean_s": self._work_time_s / nw if nw else 0.0,
                "work_max_s": self._work_max_s,
                "dropped": float(self.n_dropped),
            }

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until everything queued is written (at most ``timeout_s``); False on failure/timeout."""
        deadline = time.monotonic() + timeout_s
        if self._queue is not None and self._streams() and not self._closed:
            done = threading.Event()
            try:
                self._queue.put((_FLUSH, done), timeout=timeout_s)
            except queue.Full:
                return False
            if not done.wait(max(0.0, deadline - time.monotonic())):
                return False
        flushed = self._check_sinks(max(1e-3, deadline - time.monotonic()))
        return self.ok and flushed

    def close(self, timeout_s: float = 10.0) -> None:
        """Write everything pending, stop the worker and close the sinks (idempotent)."""
        if self._closed:
            return
        if self._queue is not None and self._worker is not None:
            try:
                self._queue.put(_STOP, timeout=timeout_s)
            except queue.Full:
                log.warning("FlightRecorder: worker queue stuck; closing without draining")
            self._worker.join(timeout_s)
        self._closed = True
        self._check_sinks(timeout_s)
        for s in (self._file, self._view):
            if s is None:
                continue
            if not s.ok:
                # rerun 0.41 can block forever in disconnect() after its file writer died (seen with
                # EFBIG): leave a failed stream alone, it holds no more data worth flushing.
                continue
            try:
                s.rec.disconnect()
            except Exception as exc:
                log.warning("FlightRecorder: closing the %s stream failed: %s", s.kind, exc)

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

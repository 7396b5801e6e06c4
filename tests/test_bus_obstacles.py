"""ObstacleMap: staleness, TTL, moving obstacles (per-step C_j, d_j), thread safety."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.bus import ObstacleMap, ObstacleSnapshot, TrackedObstacle, encode_obstacles
from flightstack.geometry import Polytope


class ManualClock:
    """A settable time source (both the stamp clock and the monotonic clock in these tests)."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def snapshot(stamp: float, obstacles: list[TrackedObstacle], seq: int = 0) -> bytes:
    return encode_obstacles(ObstacleSnapshot("uav1", stamp, seq, tuple(obstacles)))


def prism8() -> Polytope:
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    return Polytope.prism(np.c_[np.cos(ang), np.sin(ang)] + [5.0, 0.0], 0.0, 3.0, name="hex")


def test_age_and_staleness_on_monotonic_clock() -> None:
    clock, mono = ManualClock(100.0), ManualClock(5.0)
    omap = ObstacleMap("uav1", clock=clock, monotonic=mono)
    assert omap.is_stale(1e9) and omap.age_s() == float("inf") and omap.polytopes() == []
    assert omap.ingest(snapshot(100.0, [TrackedObstacle("a", Polytope.box([1, 1, 1]))])) is not None
    assert omap.age_s() == 0.0 and not omap.is_stale(0.5)
    mono.t += 0.7
    assert omap.age_s() == pytest.approx(0.7) and omap.is_stale(0.5) and not omap.is_stale(1.0)
    # A rejected message does not refresh the age.
    assert omap.ingest(b"garbage") is None
    assert omap.age_s() == pytest.approx(0.7)
    omap.clear()
    assert omap.is_stale(1e9) and omap.counts()["accepted"] == 1


def test_ttl_filters_obstacles() -> None:
    clock = ManualClock(100.0)
    omap = ObstacleMap(clock=clock)
    obs = [TrackedObstacle("short", Polytope.box([1, 1, 1]), ttl_s=0.5),
           TrackedObstacle("forever", Polytope.box([1, 1, 1], center=[4, 0, 0]))]
    omap.ingest(snapshot(100.0, obs))
    assert [o.id for o in omap.obstacles()] == ["short", "forever"]
    clock.t = 100.6
    assert [o.id for o in omap.obstacles()] == ["forever"]
    assert len(omap.polytopes()) == 1
    assert [o.id for o in omap.obstacles(100.2)] == ["short", "forever"]


def test_moving_obstacle_polytopes_at_time() -> None:
    clock = ManualClock(50.0)
    omap = ObstacleMap(clock=clock)
    v = np.array([1.0, -2.0, 0.5])
    box = Polytope.box([0.5, 0.5, 0.5], center=[1.0, 2.0, 3.0])
    omap.ingest(snapshot(49.5, [TrackedObstacle("m", box, v)]))
    (p,) = omap.polytopes()  # at t = 50.0: 0.5 s after the stamp
    np.testing.assert_allclose(p.center, [1.5, 1.0, 3.25])
    np.testing.assert_allclose(np.sort(p.vertices(), axis=0), np.sort(box.vertices() + 0.5 * v, axis=0))
    (p2,) = omap.polytopes(51.5)
    np.testing.assert_allclose(p2.center, box.center + 2.0 * v)


def test_predict_matches_independent_translation() -> None:
    clock = ManualClock(10.0)
    omap = ObstacleMap(clock=clock)
    moving = TrackedObstacle("mv", Polytope.box([0.4, 0.3, 0.2], center=[0, 3, 1]), np.array([0.0, -1.0, 0.0]))
    static = TrackedObstacle("hex", prism8())
    omap.ingest(snapshot(9.8, [moving, static]))
    pred = omap.predict(10.0, 0.1, 5)
    F = max(moving.polytope.n_faces, static.polytope.n_faces)
    assert pred.ids == ("mv", "hex") and pred.C.shape == (2, F, 3) and pred.d.shape == (5, 2, F)
    np.testing.assert_allclose(pred.t_s, 10.0 + 0.1 * np.arange(5))
    for k in range(5):
        tau = pred.t_s[k] - 9.8
        for j, ob in enumerate((moving, static)):
            ref = ob.polytope.translated(ob.velocity_enu_mps * tau)  # independent: geometry's own translation
            # the first n_faces rows are the polytope's faces, the rest repeat its last face
            n = ref.n_faces
            np.testing.assert_allclose(pred.C[j, :n], ref.A, atol=1e-12)
            np.testing.assert_allclose(pred.d[k, j, :n], ref.b, atol=1e-12)
            np.testing.assert_allclose(pred.C[j, n:], np.repeat(ref.A[-1:], F - n, axis=0), atol=1e-12)
            np.testing.assert_allclose(pred.d[k, j, n:], ref.b[-1], atol=1e-12)
            np.testing.assert_allclose(pred.center[k, j], ref.center, atol=1e-12)
        for poly, ob in zip(pred.polytopes(k), (moving, static), strict=True):
            assert poly.is_equivalent(ob.at(tau))
    # the static obstacle does not move, the moving one moved 0.1 m per step along -y
    np.testing.assert_allclose(pred.d[:, 1], np.broadcast_to(pred.d[0, 1], pred.d[:, 1].shape))
    np.testing.assert_allclose(np.diff(pred.center[:, 0, 1]), -0.1)


def test_predict_empty_and_bad_args() -> None:
    omap = ObstacleMap(clock=ManualClock(0.0))
    pred = omap.predict(None, 0.1, 3)
    assert pred.ids == () and pred.d.shape == (3, 0, 0) and pred.n_steps == 3
    with pytest.raises(ValueError, match="n_steps"):
        omap.predict(0.0, 0.0, 3)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=4),
       st.floats(0.01, 0.5), st.integers(1, 8))
def test_predict_keeps_moving_centres_inside(vels, dt, n) -> None:
    """A point moving with the obstacle stays inside its predicted halfspaces at every step."""
    omap = ObstacleMap(clock=ManualClock(0.0))
    obs = [TrackedObstacle(f"o{i}", Polytope.box([0.5, 0.5, 0.5], center=[3.0 * i, 0, 0]), np.array(v))
           for i, v in enumerate(vels)]
    omap.ingest(snapshot(0.0, obs))
    pred = omap.predict(0.0, dt, n)
    for k in range(n):
        for j, ob in enumerate(obs):
            x = ob.polytope.center + np.array(vels[j]) * k * dt
            assert np.all(pred.C[j] @ x <= pred.d[k, j] + 1e-9)
            assert not np.all(pred.C[j] @ (x + np.array([0.6, 0.0, 0.0])) <= pred.d[k, j])


def test_concurrent_ingest_and_reads() -> None:
    clock = ManualClock(1000.0)
    omap = ObstacleMap(clock=clock)
    good = [snapshot(1000.0 - 1.0 + 1e-4 * i, [TrackedObstacle(f"b{i}", Polytope.box([1, 1, 1]))], i)
            for i in range(50)]
    errors: list[BaseException] = []

    def writer(k: int) -> None:
        try:
            for i, msg in enumerate(good):
                omap.ingest(msg if (i + k) % 3 else b"{bad")
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    def reader() -> None:
        try:
            for _ in range(300):
                omap.polytopes()
                omap.is_stale(1.0)
                omap.counts()
                omap.predict(None, 0.1, 3)
        except BaseException as exc:  # pragma: no cover
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(3)] + [threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    c = omap.counts()
    assert c["accepted"] + c["rejected"] == 150
    assert c["rejected_by_reason"].get("json", 0) == 50
    assert set(c["rejected_by_reason"]) <= {"json", "out_of_order"}
    assert omap.snapshot.seq == 49  # the newest stamp always wins; older ones are out_of_order

"""Simulated perception (sim/perception.py, sim/truth.py, `flightstack perception`) over real loopback Zenoh.

The reference for "inside the sensing box" is computed independently: each obstacle's axis-aligned bounding box
by six scipy HiGHS LPs (min / max of each coordinate over A x <= b), not by the vertices the code uses.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

from flightstack import cli
from flightstack.bus import (
    ObstacleMap,
    ObstaclePublisher,
    ObstacleSubscriber,
    StatePublisher,
    open_session,
    zenoh_config,
)
from flightstack.bus.session import BusConfigError
from flightstack.geometry import Polytope
from sim.perception import (
    PerceptionConfig,
    PerceptionConfigError,
    SimPerception,
    load_world_obstacles,
    perturb_obstacle,
    pose_from_subscriber,
    world_obstacle_ids,
)
from sim.truth import (
    TruthPublisher,
    TruthSubscriber,
    add_truth_arguments,
    attach_truth_publisher,
    start_truth_from_args,
)
from sim.world import make_scenario

pytestmark = pytest.mark.timeout(60)

BOX = (20.0, 20.0, 6.0)
Q0 = [1.0, 0.0, 0.0, 0.0]


# ------------------------------------------------------------------------------------------ helpers
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(pred: Callable[[], bool], timeout_s: float = 10.0, action: Callable[[], None] | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if action is not None:
            action()
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def lp_aabb(poly: Polytope) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.empty(3), np.empty(3)
    for k in range(3):
        c = np.zeros(3)
        c[k] = 1.0
        r1 = linprog(c, A_ub=poly.A, b_ub=poly.b, bounds=[(None, None)] * 3, method="highs")
        r2 = linprog(-c, A_ub=poly.A, b_ub=poly.b, bounds=[(None, None)] * 3, method="highs")
        assert r1.status == 0 and r2.status == 0
        lo[k], hi[k] = r1.fun, -r2.fun
    return lo, hi


def reference_in_box(aabbs: list[tuple[np.ndarray, np.ndarray]], ids: list[str], pos, box=BOX) -> list[str]:
    p, h = np.asarray(pos, float), 0.5 * np.asarray(box, float)
    return [ids[j] for j, (lo, hi) in enumerate(aabbs)
            if np.all(hi >= p - h - 1e-9) and np.all(lo <= p + h + 1e-9)]


class Receiver:
    """The vehicle side: an ObstacleMap fed by a real subscriber, plus every accepted snapshot in order."""

    def __init__(self, session, vehicle: str) -> None:
        self.map = ObstacleMap(vehicle)
        self.snaps: list = []
        self.arrival_s: list[float] = []
        self._lock = threading.Lock()
        self.sub = ObstacleSubscriber(session, vehicle, self.map, on_update=self._on)

    def _on(self, snap) -> None:
        with self._lock:
            self.snaps.append(snap)
            self.arrival_s.append(time.time())

    def reset(self) -> None:
        """Forget everything received so far (a fresh map, so the counters start at zero)."""
        with self._lock:
            self.map = ObstacleMap(self.map.vehicle)
            self.sub.map = self.map
            self.snaps.clear()
            self.arrival_s.clear()

    def by_seq(self, seq: int):
        with self._lock:
            for s in self.snaps:
                if s.seq == seq:
                    return s
        return None

    def seqs(self) -> list[int]:
        with self._lock:
            return [s.seq for s in self.snaps]

    def close(self) -> None:
        self.sub.close()


@pytest.fixture(scope="module")
def sessions():
    """(perception-side session listening, vehicle-side session connected), real loopback Zenoh."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    s_perc = open_session(zenoh_config("peer", listen=[ep]))
    s_veh = open_session(zenoh_config("peer", connect=[ep]))
    # make sure the link is up before any test relies on it
    probe = TruthSubscriber(s_perc, "probe")
    tp = TruthPublisher(s_veh, "probe")
    assert wait_for(lambda: probe.latest is not None, 10.0,
                    lambda: tp.publish([0, 0, 0], [0, 0, 0], Q0, time.time()))
    probe.close()
    tp.close()
    yield s_perc, s_veh, ep
    s_veh.close()
    s_perc.close()


@pytest.fixture(scope="module")
def paper():
    sc = make_scenario("paper", 0)
    ids = world_obstacle_ids(sc.obstacles)
    return sc, ids, [lp_aabb(o) for o in sc.obstacles]


class Rig:
    """Truth publisher (vehicle side) -> TruthSubscriber -> SimPerception -> ObstaclePublisher -> Receiver."""

    def __init__(self, sessions, obstacles, vehicle: str, **cfg) -> None:
        s_perc, s_veh, _ = sessions
        self.vehicle = vehicle
        self.cfg = PerceptionConfig(vehicle=vehicle, **cfg)
        self.truth_pub = TruthPublisher(s_veh, vehicle)
        self.truth_sub = TruthSubscriber(s_perc, vehicle)
        self.pub = ObstaclePublisher(s_perc, vehicle)
        self.rx = Receiver(s_veh, vehicle)
        self.perc = SimPerception(obstacles, self.pub, self.cfg, pose_from_subscriber(self.truth_sub, 5.0))
        self._n = 0
        # the vehicle side's subscriber must be matched before the first tick (Zenoh declares are async)
        assert wait_for(lambda: self.rx.snaps, 10.0, lambda: self.pub.publish([], time.time()))
        time.sleep(0.2)  # let any probe still in flight arrive before forgetting them
        self.rx.reset()

    def set_pose(self, pos) -> None:
        """Publish a true pose and wait until perception's subscriber holds it."""
        seq = self.truth_pub.publish(pos, [0, 0, 0], Q0, time.time())
        assert self.truth_sub.wait(10.0, newer_than_seq=seq - 1) is not None
        assert np.allclose(self.truth_sub.latest.pos_enu_m, pos)

    def tick_and_receive(self, **kw):
        res = self.perc.tick(**kw)
        if res.outcome == "sent":
            assert wait_for(lambda: self.rx.by_seq(res.seq) is not None, 10.0), f"snapshot {res.seq} not received"
        return res, (self.rx.by_seq(res.seq) if res.seq is not None else None)

    def close(self) -> None:
        for x in (self.truth_pub, self.truth_sub, self.pub, self.rx):
            x.close()


# ------------------------------------------------------------------------------------------ in-process
def test_publishes_exactly_the_obstacles_in_the_box_and_follows_the_pose(sessions, paper) -> None:
    sc, ids, aabbs = paper
    rig = Rig(sessions, sc.obstacles, "uavbox")
    try:
        seen = []
        for pos in ([0.0, 0.0, 1.0], [0.0, 20.0, 1.0], [5.0, 40.0, 2.0], [-3.0, 70.0, 1.0], [0.0, 200.0, 1.0]):
            rig.set_pose(pos)
            res, snap = rig.tick_and_receive()
            assert res.outcome == "sent"
            expected = reference_in_box(aabbs, ids, pos)
            assert snap.ids == expected, f"pose {pos}"
            seen.append(tuple(expected))
            # the published geometry is the truth (no noise configured), ids are the world's
            for ob in snap.obstacles:
                j = ids.index(ob.id)
                np.testing.assert_allclose(ob.polytope.A, sc.obstacles[j].A, atol=1e-15)
                np.testing.assert_allclose(ob.polytope.b, sc.obstacles[j].b, atol=1e-12)
                assert not ob.is_moving and ob.ttl_s is None
        assert len(set(seen)) == len(seen)  # the set changed at every pose
        assert seen[-1] == () and len(seen[2]) > 0
        # a box touching an obstacle's AABB face exactly counts as inside
        lo, _ = aabbs[0]
        pos = [lo[0] - BOX[0] / 2, (lo[1] + aabbs[0][1][1]) / 2, 1.0]
        rig.set_pose(pos)
        _, snap = rig.tick_and_receive()
        assert ids[0] in snap.ids
        counts = rig.rx.map.counts()
        assert counts["rejected"] == 0 and counts["accepted"] == 6
        assert rig.perc.counts()["sent"] == 6
    finally:
        rig.close()


def test_sensing_box_size_and_world_ids(sessions, paper) -> None:
    sc, ids, aabbs = paper
    assert ids == [o.name for o in sc.obstacles] and len(set(ids)) == len(ids)
    rig = Rig(sessions, sc.obstacles, "uavsmall", sensing_box_m=(4.0, 6.0, 2.0))
    try:
        for pos in ([0.0, 10.0, 1.0], [2.0, 35.0, 3.0]):
            rig.set_pose(pos)
            _, snap = rig.tick_and_receive()
            assert snap.ids == reference_in_box(aabbs, ids, pos, (4.0, 6.0, 2.0))
    finally:
        rig.close()
    # unnamed / duplicate names -> index ids
    boxes = [Polytope.box([0.5] * 3, center=[i, 0, 0]) for i in range(3)]
    assert world_obstacle_ids(boxes) == ["obs00", "obs01", "obs02"]
    dup = [Polytope.box([0.5] * 3, name="a"), Polytope.box([0.5] * 3, center=[2, 0, 0], name="a")]
    assert world_obstacle_ids(dup) == ["obs00", "obs01"]


def test_no_pose_or_stale_pose_publishes_nothing(sessions, paper) -> None:
    sc, _, _ = paper
    s_perc, _, _ = sessions
    sub = TruthSubscriber(s_perc, "uavnopose")
    pub = ObstaclePublisher(s_perc, "uavnopose")
    perc = SimPerception(sc.obstacles, pub, PerceptionConfig(vehicle="uavnopose", max_pose_age_s=0.2),
                         pose_from_subscriber(sub, 0.2))
    try:
        assert perc.tick().outcome == "no_pose"
        sub.ingest(TruthMsg.payload("uavnopose", [0, 10, 1]), key="flightstack/uavnopose/sim/truth")
        assert perc.tick().outcome == "sent"
        time.sleep(0.3)
        assert perc.tick().outcome == "no_pose"
        c = perc.counts()
        assert c["no_pose"] == 2 and c["sent"] == 1 and c["next_seq"] == 1
    finally:
        sub.close()
        pub.close()


class TruthMsg:
    @staticmethod
    def payload(vehicle: str, pos, *, stamp_s: float | None = None, q=Q0, seq: int = 0) -> bytes:
        from flightstack.bus.schema import StateMessage, encode_state

        return encode_state(StateMessage(vehicle, time.time() if stamp_s is None else stamp_s, seq,
                                         np.asarray(pos, float), np.zeros(3), np.asarray(q, float)))


def test_dropouts_are_seeded_and_leave_seq_gaps(sessions, paper) -> None:
    sc, _, _ = paper
    obstacles = sc.obstacles[:6]
    patterns = {}
    for name, seed in (("uavdropa", 7), ("uavdropb", 7), ("uavdropc", 8)):
        rig = Rig(sessions, obstacles, name, dropout=0.3, seed=seed)
        try:
            rig.set_pose([0.0, 10.0, 1.0])
            outcomes = []
            for _ in range(120):
                outcomes.append(rig.perc.tick())
                time.sleep(0.002)
            sent = [r.seq for r in outcomes if r.outcome == "sent"]
            dropped = [r.seq for r in outcomes if r.outcome == "dropped"]
            assert sorted(sent + dropped) == list(range(120))  # every tick consumed one seq
            assert wait_for(lambda s=sent, r=rig: set(r.rx.seqs()) == set(s), 10.0)  # exactly the sent ones arrive
            share = len(dropped) / 120
            assert abs(share - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 120), share
            assert rig.rx.map.counts()["rejected"] == 0
            patterns[name] = tuple(dropped)
        finally:
            rig.close()
    assert patterns["uavdropa"] == patterns["uavdropb"]
    assert patterns["uavdropa"] != patterns["uavdropc"]


def test_noise_never_shrinks_and_is_seeded(sessions, paper) -> None:
    sc, ids, _ = paper
    pos = [0.0, 40.0, 1.0]
    got = {}
    for name, seed in (("uavnoisea", 3), ("uavnoiseb", 3), ("uavnoisec", 4)):
        rig = Rig(sessions, sc.obstacles, name, translate_std_m=0.3, inflate_std_m=0.2, seed=seed)
        try:
            rig.set_pose(pos)
            snaps = [rig.tick_and_receive()[1] for _ in range(5)]
            assert rig.rx.map.counts()["rejected"] == 0
            for snap in snaps:
                assert len(snap.obstacles) > 3
                for ob in snap.obstacles:
                    truth = sc.obstacles[ids.index(ob.id)]
                    assert np.all(ob.polytope.contains(truth.vertices(), tol=1e-9))  # covers the truth
                    assert np.all(ob.polytope.b >= truth.b - 1e-12)
            moved = [np.linalg.norm(ob.polytope.center - sc.obstacles[ids.index(ob.id)].center)
                     for s in snaps for ob in s.obstacles]
            assert np.median(moved) > 0.05  # noise was applied
            got[name] = [[(o.id, o.polytope.b.tobytes()) for o in s.obstacles] for s in snaps]
        finally:
            rig.close()
    assert got["uavnoisea"] == got["uavnoiseb"]
    assert got["uavnoisea"] != got["uavnoisec"]


def test_noise_statistics_and_allow_shrink() -> None:
    truth = Polytope.box([1.0, 2.0, 0.5], center=[3.0, 4.0, 1.0])
    rng = np.random.default_rng(0)
    shifts, infl = [], []
    for _ in range(400):
        p = perturb_obstacle(truth, rng, translate_std_m=0.3, inflate_std_m=0.0, allow_shrink=True)
        shifts.append(p.center - truth.center)
        np.testing.assert_allclose(p.b - truth.b, p.A @ (p.center - truth.center), atol=1e-12)  # pure translation
        q = perturb_obstacle(truth, rng, translate_std_m=0.0, inflate_std_m=0.2)
        infl.append(float(np.mean(q.b - truth.b)))
        assert np.allclose(q.b - truth.b, q.b[0] - truth.b[0])  # uniform outward offset
    shifts = np.array(shifts)
    assert np.all(np.abs(shifts.mean(axis=0)) < 4 * 0.3 / math.sqrt(400))
    assert np.all(np.abs(shifts.std(axis=0) - 0.3) < 0.05)
    infl = np.array(infl)
    assert np.all(infl >= 0) and abs(infl.mean() - 0.2 * math.sqrt(2 / math.pi)) < 0.03  # half-normal mean
    # allow_shrink: some observations miss part of the truth, all stay valid polytopes with an interior
    rng = np.random.default_rng(1)
    misses = 0
    for _ in range(50):
        p = perturb_obstacle(truth, rng, translate_std_m=0.0, inflate_std_m=0.3, allow_shrink=True)
        assert p.chebyshev_center()[1] > 0.2
        misses += not bool(np.all(p.contains(truth.vertices(), tol=1e-9)))
    assert 10 < misses < 40
    # default: never shrinks, whatever the draw
    rng = np.random.default_rng(2)
    for _ in range(50):
        p = perturb_obstacle(truth, rng, translate_std_m=0.5, inflate_std_m=0.3)
        assert np.all(p.contains(truth.vertices(), tol=1e-9))


def test_late_stamps_and_delayed_sending(sessions, paper) -> None:
    sc, _, _ = paper
    obstacles = sc.obstacles[:4]
    # stamps older than the send time by stamp_lag_s; still accepted (1 s < BusLimits.max_past_s)
    rig = Rig(sessions, obstacles, "uavlag", stamp_lag_s=1.0)
    try:
        rig.set_pose([0.0, 10.0, 1.0])
        now = time.time()
        res, snap = rig.tick_and_receive(now_s=now)
        assert res.late and snap.stamp_s == pytest.approx(now - 1.0, abs=1e-6)
        assert rig.rx.map.counts()["rejected"] == 0
    finally:
        rig.close()
    # a lag beyond the receivers' max_past_s: every snapshot is rejected as stamp_past (receiver behaviour)
    rig = Rig(sessions, obstacles, "uavlag6", stamp_lag_s=6.0)
    try:
        rig.set_pose([0.0, 10.0, 1.0])
        rig.perc.tick()
        assert wait_for(lambda: rig.rx.map.counts()["rejected"] == 1, 10.0)
        assert rig.rx.map.counts()["rejected_by_reason"] == {"stamp_past": 1} and rig.rx.map.snapshot is None
    finally:
        rig.close()
    # late_share: a seeded share of snapshots is late
    rig = Rig(sessions, obstacles, "uavshare", stamp_lag_s=0.5, late_share=0.4, seed=5)
    try:
        rig.set_pose([0.0, 10.0, 1.0])
        late = [rig.perc.tick().late for _ in range(100)]
        assert abs(np.mean(late) - 0.4) < 4 * math.sqrt(0.4 * 0.6 / 100)
        assert rig.perc.counts()["late"] == sum(late)
    finally:
        rig.close()
    # delayed sending, through the real-time loop: arrival - stamp >= send_delay_s
    rig = Rig(sessions, obstacles, "uavdelay", send_delay_s=0.3, rate_hz=20.0)
    stop = threading.Event()
    th = threading.Thread(target=rig.perc.run, args=(stop,), kwargs={"duration_s": 5.0})
    try:
        rig.set_pose([0.0, 10.0, 1.0])
        t_start = time.time()
        th.start()
        assert wait_for(lambda: len(rig.rx.snaps) >= 8, 10.0)
        stop.set()
        th.join(5.0)
        assert not th.is_alive()
        lat = np.array(rig.rx.arrival_s) - np.array([s.stamp_s for s in rig.rx.snaps])
        assert np.all(lat >= 0.3 - 0.005) and np.median(lat) < 0.3 + 0.15, lat
        assert rig.rx.snaps[0].stamp_s >= t_start - 0.01
        assert rig.rx.seqs() == sorted(rig.rx.seqs())
        c = rig.perc.counts()
        assert c["late"] == c["ticks"] and c["queued"] == 0 and rig.rx.map.counts()["rejected"] == 0
        # the loop ticks at about rate_hz
        gaps = np.diff([s.stamp_s for s in rig.rx.snaps])
        assert abs(np.median(gaps) - 0.05) < 0.02, gaps
    finally:
        stop.set()
        if th.is_alive():
            th.join(5.0)
        rig.close()


def test_ttl_and_config_validation(sessions, paper) -> None:
    sc, _, _ = paper
    rig = Rig(sessions, sc.obstacles[:3], "uavttl", ttl_s=0.7)
    try:
        rig.set_pose([0.0, 10.0, 1.0])
        _, snap = rig.tick_and_receive()
        assert snap.obstacles and all(o.ttl_s == pytest.approx(0.7) for o in snap.obstacles)
    finally:
        rig.close()
    bad = [("rate_hz", 0.0), ("rate_hz", 500.0), ("dropout", 1.0), ("dropout", -0.1), ("late_share", 1.5),
           ("translate_std_m", -1.0), ("inflate_std_m", float("nan")), ("stamp_lag_s", -1.0),
           ("send_delay_s", 100.0), ("ttl_s", 0.0), ("max_pose_age_s", 0.0), ("seed", -1), ("seed", 1.5),
           ("vehicle", "uav/1"), ("sensing_box_m", (1.0, 2.0)), ("sensing_box_m", (1.0, 0.0, 2.0))]
    for field, value in bad:
        with pytest.raises(PerceptionConfigError, match=field):
            PerceptionConfig(**{field: value})
    s_perc, _, _ = sessions
    pub = ObstaclePublisher(s_perc, "uavcfg")
    try:
        with pytest.raises(PerceptionConfigError, match="publisher.vehicle"):
            SimPerception(sc.obstacles, pub, PerceptionConfig(vehicle="other"), lambda: None)
        with pytest.raises(PerceptionConfigError, match="duplicates"):
            SimPerception(sc.obstacles[:2], pub, PerceptionConfig(vehicle="uavcfg"), lambda: None, ids=["a", "a"])
        with pytest.raises(PerceptionConfigError, match=r"ids\[0\]"):
            SimPerception(sc.obstacles[:1], pub, PerceptionConfig(vehicle="uavcfg"), lambda: None, ids=["a b"])
    finally:
        pub.close()


def test_truth_subscriber_validates(sessions) -> None:
    s_perc, _, _ = sessions
    sub = TruthSubscriber(s_perc, "uavtv")
    key = "flightstack/uavtv/sim/truth"
    try:
        t = time.time()
        assert sub.ingest(TruthMsg.payload("uavtv", [1, 2, 3], stamp_s=t), key=key) is not None
        assert sub.ingest(TruthMsg.payload("uavtv", [9, 9, 9], stamp_s=t - 0.1), key=key) is None  # out of order
        assert sub.ingest(TruthMsg.payload("other", [9, 9, 9]), key=key) is None  # vehicle field != ours
        assert sub.ingest(TruthMsg.payload("uavtv", [9, 9, 9]), key="flightstack/other/sim/truth") is None
        assert sub.ingest(TruthMsg.payload("uavtv", [9, 9, 9], q=[2, 0, 0, 0]), key=key) is None  # non-unit q
        assert sub.ingest(TruthMsg.payload("uavtv", [9, 9, 9], stamp_s=t + 10), key=key) is None  # future
        assert sub.ingest(b"{not json", key=key) is None
        assert sub.ingest(TruthMsg.payload("uavtv", [9, 9, 9]), key=key, encoding="text/plain") is None
        assert np.allclose(sub.latest.pos_enu_m, [1, 2, 3])
        assert sub.counts()["rejected_by_reason"] == {"out_of_order": 1, "vehicle": 2, "range": 1,
                                                      "stamp_future": 1, "json": 1, "encoding": 1}
        with pytest.raises(ValueError, match="pos_enu_m"):
            TruthPublisher(s_perc, "uavtv").publish([0, float("nan"), 0], [0, 0, 0], Q0, t)
    finally:
        sub.close()


def test_attach_truth_publisher_to_the_mock_autopilot(sessions, free_udp_port) -> None:
    from sim.autopilot import AutopilotConfig, MockAutopilot

    s_perc, s_veh, ep = sessions
    ap = MockAutopilot(AutopilotConfig(listen_port=free_udp_port, send_port=0, start_enu_m=(1.0, 2.0, 0.0),
                                       record=False))
    sub = TruthSubscriber(s_perc, "uavap")
    th = threading.Thread(target=ap.run, kwargs={"duration_s": 20.0}, daemon=True)
    th.start()
    feed = attach_truth_publisher(ap, s_veh, "uavap", rate_hz=50.0)
    try:
        assert sub.wait(10.0) is not None
        n0, t0 = sub.latest.seq, time.monotonic()
        time.sleep(1.0)
        msg = sub.latest
        rate = (msg.seq - n0) / (time.monotonic() - t0)
        assert 25.0 < rate < 60.0, rate
        st = ap.plant.state
        np.testing.assert_allclose(msg.pos_enu_m, st.pos_enu_m, atol=0.02)  # on the ground at the start
        np.testing.assert_allclose(msg.pos_enu_m[:2], [1.0, 2.0], atol=0.02)
        np.testing.assert_allclose(msg.quat_wxyz, st.quat_wxyz, atol=1e-3)
        assert sub.counts()["rejected"] == 0 and feed.n_errors == 0 and feed.n_published >= msg.seq
    finally:
        feed.close()
        ap.stop()
        th.join(10.0)
        sub.close()
    assert not feed.thread.is_alive() and not th.is_alive()


def test_truth_cli_helpers() -> None:
    import argparse

    p = argparse.ArgumentParser()
    add_truth_arguments(p)
    assert start_truth_from_args(object(), p.parse_args([])) is None
    with pytest.raises(BusConfigError, match="non-loopback"):
        start_truth_from_args(object(), p.parse_args(["--zenoh-connect", "tcp/192.168.1.2:7447"]))
    with pytest.raises(ValueError, match="truth-rate"):
        start_truth_from_args(object(), p.parse_args(["--zenoh-listen", "tcp/127.0.0.1:1", "--truth-rate", "0"]))


# ------------------------------------------------------------------------------------------ CLI
def test_bad_cli_arguments_give_clear_errors(tmp_path, capsys) -> None:
    bad_world = tmp_path / "world.json"
    bad_world.write_text(json.dumps({"obstacles": [{"id": 0, "A": [[1, 0, 0]], "b": [1]}]}))
    cases = [
        ([], "exactly one world"),
        (["--scenario", "paper", "--world", str(tmp_path)], "exactly one world"),
        (["--scenario", "nope"], "unknown name 'nope'"),
        (["--scenario", "wall", "--seed", "-1"], "seed"),
        (["--scenario", "wall", "--dropout", "1"], "--dropout"),
        (["--scenario", "wall", "--rate-hz", "0"], "--rate-hz"),
        (["--scenario", "wall", "--noise-inflate", "-0.1"], "--noise-inflate"),
        (["--scenario", "wall", "--late-share", "2"], "--late-share"),
        (["--scenario", "wall", "--sensing-box", "1", "0", "1"], "--sensing-box"),
        (["--scenario", "wall", "--vehicle", "a/b"], "--vehicle"),
        (["--scenario", "wall", "--duration", "0"], "--duration"),
        (["--scenario", "wall", "--zenoh-connect", "tcp/10.1.2.3:7447"], "non-loopback"),
        (["--scenario", "wall", "--zenoh-listen", "tcp/localhost:7447"], "IP literal"),
        (["--scenario", "wall", "--zenoh-listen", "udpx/127.0.0.1:1"], "proto"),
        (["--world", str(tmp_path / "missing")], "does not exist"),
        (["--world", str(bad_world)], "obstacles[0]"),
    ]
    for argv, needle in cases:
        rc = cli.main(["perception", *argv])
        err = capsys.readouterr().err
        assert rc == 2, (argv, err)
        assert err.startswith("perception: ") and needle in err, (argv, err)
    with pytest.raises(SystemExit) as exc:
        cli.main(["perception", "--scenario", "wall", "--rate-hz", "fast"])
    assert exc.value.code == 2 and "--rate-hz" in capsys.readouterr().err


def _spawn(argv: list[str], tmp_path: Path) -> subprocess.Popen:
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path),
           "XDG_DATA_HOME": str(tmp_path), "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return subprocess.Popen([sys.executable, "-m", "flightstack.cli", "perception", *argv], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc: subprocess.Popen) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=15.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=5.0)
        raise AssertionError(f"perception ignored SIGTERM; output:\n{out}") from None
    return proc.returncode, out


def test_process_end_to_end_truth_pose_and_sigterm(tmp_path, paper) -> None:
    sc, ids, aabbs = paper
    ep = f"tcp/127.0.0.1:{free_port()}"
    summary = tmp_path / "summary.json"
    proc = _spawn(["--scenario", "paper", "--seed", "0", "--vehicle", "uavproc", "--zenoh-listen", ep,
                   "--rate-hz", "20", "--summary", str(summary)], tmp_path)
    sess = None
    try:
        sess = open_session(zenoh_config("peer", connect=[ep]))
        tp = TruthPublisher(sess, "uavproc")
        rx = Receiver(sess, "uavproc")
        for pos in ([0.0, 5.0, 1.0], [0.0, 45.0, 2.0]):
            expected = reference_in_box(aabbs, ids, pos)
            t_pose = time.time()

            def fresh(pos=pos, t_pose=t_pose, expected=expected) -> bool:
                tp.publish(pos, [0, 0, 0], Q0, time.time())
                with rx._lock:
                    new = [s for s in rx.snaps if s.stamp_s > t_pose + 0.15]
                return len(new) >= 3

            assert wait_for(fresh, 25.0), proc.poll()
            with rx._lock:
                new = [s for s in rx.snaps if s.stamp_s > t_pose + 0.15]
            assert all(s.ids == expected for s in new), (pos, [s.ids for s in new], expected)
        assert rx.map.counts()["rejected"] == 0
        rc, out = _stop(proc)
        assert rc == 0, out
        assert "perception: stopped" in out
        data = json.loads(summary.read_text())
        assert data["counts"]["sent"] >= len(rx.snaps) and data["counts"]["errors"] == 0
        assert data["pose"]["key"] == "flightstack/uavproc/sim/truth" and data["pose"]["accepted"] > 0
        rx.close()
        tp.close()
    finally:
        if proc.poll() is None:
            _stop(proc)
        if sess is not None:
            sess.close()


def test_process_world_file_and_state_pose_source(tmp_path) -> None:
    # a world.json in sim/flight_io.py's format (obstacles: [{id, A, b, center, name}])
    obs = [Polytope.box([0.5, 0.5, 1.0], center=[0.0, 3.0, 1.0], name="near"),
           Polytope.box([0.5, 0.5, 1.0], center=[0.0, 30.0, 1.0], name="")]
    world = {"schema": "flightstack.world/1",
             "obstacles": [{"id": j, "A": o.A.tolist(), "b": o.b.tolist(), "center": o.center.tolist(),
                            "name": o.name} for j, o in enumerate(obs)],
             "robot_parts": [], "goal": [0, 40, 1]}
    (tmp_path / "world.json").write_text(json.dumps(world))
    loaded = load_world_obstacles(tmp_path)
    assert len(loaded) == 2 and loaded[0].is_equivalent(obs[0]) and world_obstacle_ids(loaded) == ["obs00", "obs01"]
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = _spawn(["--world", str(tmp_path / "world.json"), "--vehicle", "uavst", "--zenoh-connect", ep,
                   "--pose-source", "state", "--rate-hz", "20"], tmp_path)
    sess = None
    try:
        sess = open_session(zenoh_config("peer", listen=[ep]))
        sp = StatePublisher(sess, "uavst")
        rx = Receiver(sess, "uavst")
        for pos, expected in (([0.0, 0.0, 1.0], ["obs00"]), ([0.0, 25.0, 1.0], ["obs01"]),
                              ([0.0, 60.0, 1.0], [])):
            t_pose = time.time()
            assert wait_for(lambda t_pose=t_pose: any(s.stamp_s > t_pose + 0.15 for s in list(rx.snaps)), 25.0,
                            lambda pos=pos: sp.publish(pos, [0, 0, 0], Q0, time.time())), proc.poll()
            with rx._lock:
                new = [s for s in rx.snaps if s.stamp_s > t_pose + 0.15]
            assert all(s.ids == expected for s in new), (pos, [s.ids for s in new])
        assert rx.map.counts()["rejected"] == 0
        rc, out = _stop(proc)
        assert rc == 0, out
        rx.close()
        sp.close()
    finally:
        if proc.poll() is None:
            _stop(proc)
        if sess is not None:
            sess.close()


def test_frame_map_moves_the_published_map_but_not_what_is_sensed(sessions, paper) -> None:
    """``offset``: the map goes out in another frame (the autopilot's estimate frame), ``x -> R x + p``; which
    obstacles are sensed is still decided by the true pose in the world frame; no frame map -> nothing sent."""
    sc, _, _ = paper
    s_perc, _, _ = sessions
    yaw = np.radians(4.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    p = np.array([0.3, -0.2, 0.6])
    frame: list = [(R, p)]
    pub = ObstaclePublisher(s_perc, "uavframe")
    true_pos = np.array([0.0, 10.0, 1.0])
    perc = SimPerception(sc.obstacles, pub, PerceptionConfig(vehicle="uavframe"), lambda: true_pos,
                         offset=lambda: frame[0])
    plain = SimPerception(sc.obstacles, pub, PerceptionConfig(vehicle="uavframe"), lambda: true_pos)
    try:
        snap = perc.snapshot_at(true_pos, time.time(), 0, frame[0])
        ref = plain.snapshot_at(true_pos, time.time(), 0)
        assert [o.id for o in snap.obstacles] == [o.id for o in ref.obstacles] and snap.obstacles
        for got, world in zip(snap.obstacles, ref.obstacles, strict=True):
            c_world = world.polytope.center
            np.testing.assert_allclose(got.polytope.center, R @ c_world + p, atol=1e-9)
            assert got.polytope.contains(R @ c_world + p) and not np.allclose(got.polytope.b, world.polytope.b)
        assert perc.tick().outcome == "sent"
        frame[0] = None
        assert perc.tick().outcome == "no_pose"
    finally:
        pub.close()

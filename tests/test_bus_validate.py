"""Bus message validation, message by message: every malformed input is rejected with its reason."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightstack.bus import (
    REJECT_REASONS,
    BusLimits,
    BusMessageError,
    ObstacleMap,
    ObstacleSnapshot,
    PlanMessage,
    StateMessage,
    StatusMessage,
    TrackedObstacle,
    decode_obstacles,
    decode_plan,
    decode_state,
    decode_status,
    encode_obstacles,
    encode_plan,
    encode_state,
    encode_status,
)
from flightstack.geometry import Polytope

NOW = 1_000_000.0


def good_obstacles() -> dict:
    """A valid snapshot: one H-rep (an oriented prism-like polytope), one rotated moving box."""
    A = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [1, 1, 0]]
    b = [2.0, -1.0, 1.0, 1.0, 3.0, 0.0, 2.5]
    return {
        "schema": "flightstack.obstacles", "version": 1, "vehicle": "uav1", "frame": "enu",
        "stamp_s": NOW - 0.1, "seq": 3,
        "obstacles": [
            {"id": "wall-1", "type": "hrep", "A": A, "b": b},
            {"id": "box.2", "type": "box", "half_extents_m": [0.5, 0.25, 1.0], "center_enu_m": [3.0, 4.0, 1.0],
             "quat_wxyz": [math.cos(0.3), 0.0, 0.0, math.sin(0.3)], "velocity_enu_mps": [0.5, 0.0, 0.0],
             "ttl_s": 2.0},
        ],
    }


OVERFLOW = "__overflow__"  # replaced by the literal 1e999 (parses to inf) in the JSON text


def dumps(obj: dict) -> bytes:
    return json.dumps(obj, allow_nan=True).replace(f'"{OVERFLOW}"', "1e999").encode()


def test_good_snapshot_decodes_to_validated_polytopes() -> None:
    snap = decode_obstacles(dumps(good_obstacles()), now_s=NOW, vehicle="uav1")
    assert snap.vehicle == "uav1" and snap.seq == 3 and snap.ids == ["wall-1", "box.2"]
    wall, box = snap.obstacles
    assert wall.polytope.n_faces == 7 and not wall.is_moving and wall.ttl_s is None
    # x in [1, 2], |y| <= 1, z in [0, 3], x + y <= 2.5 (unit-normalised on construction)
    assert wall.polytope.contains([1.5, 0.0, 1.0]) and not wall.polytope.contains([1.9, 0.9, 1.0])
    assert box.is_moving and box.ttl_s == 2.0
    np.testing.assert_allclose(box.polytope.center, [3.0, 4.0, 1.0])
    # rotated by 0.6 rad about z: the local x axis (half extent 0.5) points at (cos 0.6, sin 0.6, 0)
    tip = np.array([3.0, 4.0, 1.0]) + 0.499 * np.array([math.cos(0.6), math.sin(0.6), 0.0])
    assert box.polytope.contains(tip)
    assert not box.polytope.contains(np.array([3.0, 4.0, 1.0]) + 0.3 * np.array([-math.sin(0.6), math.cos(0.6), 0]))


def test_round_trip_encode_decode() -> None:
    snap = decode_obstacles(dumps(good_obstacles()), now_s=NOW)
    again = decode_obstacles(encode_obstacles(snap), now_s=NOW)
    assert again.ids == snap.ids and again.stamp_s == snap.stamp_s and again.seq == snap.seq
    for a, b in zip(again.obstacles, snap.obstacles, strict=True):
        np.testing.assert_allclose(a.polytope.A, b.polytope.A, atol=1e-12)
        np.testing.assert_allclose(a.polytope.b, b.polytope.b, atol=1e-12)
        np.testing.assert_allclose(a.polytope.center, b.polytope.center, atol=1e-12)
        np.testing.assert_array_equal(a.velocity_enu_mps, b.velocity_enu_mps)
        assert a.ttl_s == b.ttl_s


def _set(path: list, value):
    def mut(d: dict) -> None:
        cur = d
        for p in path[:-1]:
            cur = cur[p]
        if value is _DEL:
            del cur[path[-1]]
        else:
            cur[path[-1]] = value
    return mut


_DEL = object()
_UNBOUNDED = {"id": "u", "type": "hrep", "A": [[0, 0, 1], [1, 0, 1], [0, 1, 1], [-1, -1, 1]], "b": [1, 1, 1, 1]}
_EMPTY = {"id": "e", "type": "hrep", "A": [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
          "b": [1.0, -2.0, 1.0, 1.0, 1.0, 1.0]}  # x <= 1 and x >= 2
_FLAT = {"id": "f", "type": "hrep", "A": [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
         "b": [1.0, -1.0, 1.0, 1.0, 1.0, 1.0]}  # x = 1: no interior
_MANY_FACES = {"id": "m", "type": "hrep",
               "A": [[math.cos(a), math.sin(a), 0.0] for a in np.linspace(0, 2 * math.pi, 40, endpoint=False)]
               + [[0, 0, 1], [0, 0, -1]], "b": [1.0] * 42}

# (case id, mutation of a good snapshot, expected reason, expected field (substring))
CASES = [
    ("wrong-schema", _set(["schema"], "flightstack.state"), "schema", "schema"),
    ("missing-schema", _set(["schema"], _DEL), "schema", "schema"),
    ("version-2", _set(["version"], 2), "version", "version"),
    ("version-string", _set(["version"], "1"), "version", "version"),
    ("version-bool", _set(["version"], True), "version", "version"),
    ("missing-vehicle", _set(["vehicle"], _DEL), "field", "vehicle"),
    ("vehicle-with-slash", _set(["vehicle"], "uav/1"), "field", "vehicle"),
    ("vehicle-wildcard", _set(["vehicle"], "*"), "field", "vehicle"),
    ("other-vehicle", _set(["vehicle"], "uav2"), "vehicle", "vehicle"),
    ("frame-ned", _set(["frame"], "ned"), "frame", "frame"),
    ("stamp-string", _set(["stamp_s"], "now"), "field", "stamp_s"),
    ("stamp-nan", _set(["stamp_s"], math.nan), "non_finite", "payload"),
    ("stamp-huge", _set(["stamp_s"], OVERFLOW), "non_finite", "stamp_s"),
    ("stamp-future", _set(["stamp_s"], NOW + 5.0), "stamp_future", "stamp_s"),
    ("stamp-far-past", _set(["stamp_s"], NOW - 60.0), "stamp_past", "stamp_s"),
    ("seq-negative", _set(["seq"], -1), "range", "seq"),
    ("seq-float", _set(["seq"], 1.5), "field", "seq"),
    ("obstacles-missing", _set(["obstacles"], _DEL), "field", "obstacles"),
    ("obstacles-object", _set(["obstacles"], {"a": 1}), "field", "obstacles"),
    ("obstacle-not-object", _set(["obstacles", 0], [1, 2]), "field", "obstacles[0]"),
    ("id-missing", _set(["obstacles", 0, "id"], _DEL), "field", "obstacles[0].id"),
    ("id-with-slash", _set(["obstacles", 0, "id"], "a/b"), "field", "obstacles[0].id"),
    ("id-duplicate", _set(["obstacles", 1, "id"], "wall-1"), "duplicate_id", "obstacles[1].id"),
    ("type-unknown", _set(["obstacles", 0, "type"], "sphere"), "field", "obstacles[0].type"),
    ("A-nan", _set(["obstacles", 0, "A", 2, 1], math.nan), "non_finite", "payload"),
    ("A-inf-literal", _set(["obstacles", 0, "A", 2, 1], math.inf), "non_finite", "payload"),
    ("b-overflow", _set(["obstacles", 0, "b", 1], OVERFLOW), "non_finite", "obstacles[0].b"),
    ("A-two-columns", _set(["obstacles", 0, "A"], [[1, 0]] * 7), "shape", "obstacles[0].A"),
    ("A-ragged", _set(["obstacles", 0, "A", 3], [0, 1]), "shape", "obstacles[0].A"),
    ("A-string-entry", _set(["obstacles", 0, "A", 0, 0], "1"), "field", "obstacles[0].A"),
    ("A-bool-entry", _set(["obstacles", 0, "A", 0, 0], True), "field", "obstacles[0].A"),
    ("A-flat-list", _set(["obstacles", 0, "A"], [1, 0, 0]), "shape", "obstacles[0].A"),
    ("b-wrong-length", _set(["obstacles", 0, "b"], [1.0, 2.0]), "shape", "obstacles[0].b"),
    ("b-missing", _set(["obstacles", 0, "b"], _DEL), "field", "obstacles[0].b"),
    ("center-shape", _set(["obstacles", 0, "center"], [1.0, 2.0]), "shape", "obstacles[0].center"),
    ("b-far-away", _set(["obstacles", 0, "b", 0], 1e7), "range", "obstacles[0].b"),
    ("unbounded", _set(["obstacles", 0], _UNBOUNDED), "geometry", "obstacles[0]"),
    ("empty", _set(["obstacles", 0], _EMPTY), "geometry", "obstacles[0]"),
    ("flat", _set(["obstacles", 0], _FLAT), "geometry", "obstacles[0]"),
    ("three-faces", _set(["obstacles", 0, "A"], [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "shape", "obstacles[0].b"),
    ("too-many-faces", _set(["obstacles", 0], _MANY_FACES), "too_many_faces", "obstacles[0].A"),
    ("too-many-obstacles", _set(["obstacles"], [{**_EMPTY, "id": f"o{i}"} for i in range(65)]),
     "too_many_obstacles", "obstacles"),
    ("box-negative-extent", _set(["obstacles", 1, "half_extents_m", 2], -1.0), "range", "half_extents_m"),
    ("box-zero-extent", _set(["obstacles", 1, "half_extents_m", 0], 0.0), "range", "half_extents_m"),
    ("box-center-missing", _set(["obstacles", 1, "center_enu_m"], _DEL), "field", "center_enu_m"),
    ("box-quat-not-unit", _set(["obstacles", 1, "quat_wxyz"], [1.0, 1.0, 0.0, 0.0]), "range", "quat_wxyz"),
    ("box-quat-shape", _set(["obstacles", 1, "quat_wxyz"], [1.0, 0.0, 0.0]), "shape", "quat_wxyz"),
    ("velocity-too-fast", _set(["obstacles", 1, "velocity_enu_mps"], [500.0, 0, 0]), "range", "velocity_enu_mps"),
    ("velocity-nan", _set(["obstacles", 1, "velocity_enu_mps", 1], math.nan), "non_finite", "payload"),
    ("ttl-negative", _set(["obstacles", 1, "ttl_s"], -1.0), "range", "ttl_s"),
    ("ttl-zero", _set(["obstacles", 1, "ttl_s"], 0.0), "range", "ttl_s"),
    ("ttl-string", _set(["obstacles", 1, "ttl_s"], "2"), "field", "ttl_s"),
]


@pytest.mark.parametrize("mutate,reason,field", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_each_malformed_snapshot_is_rejected(mutate, reason: str, field: str) -> None:
    bad = copy.deepcopy(good_obstacles())
    mutate(bad)
    payload = dumps(bad)
    with pytest.raises(BusMessageError) as ei:
        decode_obstacles(payload, now_s=NOW, vehicle="uav1")
    err = ei.value
    assert isinstance(err, ValueError)
    assert err.reason == reason, str(err)
    assert field in err.field, str(err)
    assert err.field in str(err) and "expected" in str(err)

    # The same message through the map: counted under its reason, the last good map stays in force.
    omap = ObstacleMap("uav1", clock=lambda: NOW)
    assert omap.ingest(dumps(good_obstacles())) is not None
    assert omap.ingest(payload) is None
    assert omap.snapshot is not None and omap.snapshot.ids == ["wall-1", "box.2"]
    assert omap.counts() == {"accepted": 1, "rejected": 1, "rejected_by_reason": {reason: 1}}
    assert omap.stats.recent()[-1].reason == reason


RAW_CASES = [
    ("truncated", dumps(good_obstacles())[:-5], "json"),
    ("not-utf8", b"\xff\xfe{}", "json"),
    ("array", b"[1, 2, 3]", "json"),
    ("number", b"42", "json"),
    ("empty", b"", "json"),
    ("duplicate-key", b'{"schema": "flightstack.obstacles", "schema": "x"}', "json"),
    ("nan-literal", b'{"schema": NaN}', "non_finite"),
    ("deep-nesting", b"[" * 150_000 + b"]" * 150_000, "payload_size"),
    ("deep-nesting-small", b"[" * 20_000 + b"]" * 20_000, "json"),
]


@pytest.mark.parametrize("payload,reason", [c[1:] for c in RAW_CASES], ids=[c[0] for c in RAW_CASES])
def test_raw_payload_rejections(payload: bytes, reason: str) -> None:
    with pytest.raises(BusMessageError) as ei:
        decode_obstacles(payload, now_s=NOW)
    assert ei.value.reason == reason, str(ei.value)


def test_oversized_payload_rejected_before_parsing() -> None:
    limits = BusLimits(max_payload_bytes=1000)
    big = good_obstacles()
    big["pad"] = "x" * 2000
    with pytest.raises(BusMessageError) as ei:
        decode_obstacles(dumps(big), limits=limits, now_s=NOW)
    assert ei.value.reason == "payload_size" and "1000" in str(ei.value)


def test_encoding_and_order_rejections_in_map() -> None:
    t = [NOW]
    omap = ObstacleMap("uav1", clock=lambda: t[0])
    assert omap.ingest(dumps(good_obstacles()), encoding="application/json") is not None
    assert omap.ingest(dumps(good_obstacles()), encoding="text/plain") is None
    older = good_obstacles()
    older["stamp_s"] = NOW - 1.0
    assert omap.ingest(dumps(older)) is None
    newer = good_obstacles()
    newer["stamp_s"] = NOW
    newer["obstacles"] = newer["obstacles"][:1]
    assert omap.ingest(dumps(newer), encoding="application/json;flightstack.obstacles") is not None
    assert omap.snapshot.ids == ["wall-1"]
    c = omap.counts()
    assert c["accepted"] == 2 and c["rejected_by_reason"] == {"encoding": 1, "out_of_order": 1}
    assert set(c["rejected_by_reason"]) <= set(REJECT_REASONS)


def test_stamp_checks_can_be_disabled_for_replay() -> None:
    omap = ObstacleMap(check_stamps=False)
    old = good_obstacles()
    old["stamp_s"] = 5.0
    assert omap.ingest(dumps(old)) is not None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_random_bytes_never_crash(payload: bytes) -> None:
    omap = ObstacleMap(clock=lambda: NOW)
    assert omap.ingest(payload) is None
    assert omap.counts()["rejected"] == 1


_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=5),
    lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=5), ch, max_size=4),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["obstacles", "A", "b", "type", "half_extents_m", "stamp_s", "velocity_enu_mps"]), _json)
def test_random_field_values_never_crash(name: str, value) -> None:
    bad = good_obstacles()
    if name in ("stamp_s", "obstacles"):
        bad[name] = value
    else:
        bad["obstacles"][0 if name in ("A", "b") else 1][name] = value
    omap = ObstacleMap(clock=lambda: NOW)
    res = omap.ingest(json.dumps(bad, allow_nan=True))
    c = omap.counts()
    assert c["accepted"] + c["rejected"] == 1
    if res is None:
        assert set(c["rejected_by_reason"]) <= set(REJECT_REASONS)


# ------------------------------------------------------------------ state / plan / status
def test_state_message_round_trip_and_rejections() -> None:
    msg = StateMessage("uav2", NOW, 7, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.0, -0.2]),
                       np.array([math.cos(0.2), 0.0, 0.0, math.sin(0.2)]), np.array([0.0, 0.0, 0.1]))
    back = decode_state(encode_state(msg), now_s=NOW, vehicle="uav2")
    np.testing.assert_allclose(back.pos_enu_m, msg.pos_enu_m)
    np.testing.assert_allclose(back.quat_wxyz, msg.quat_wxyz)
    np.testing.assert_allclose(back.omega_flu_radps, msg.omega_flu_radps)
    base = json.loads(encode_state(msg))
    for mutate, reason in [
        (_set(["quat_wxyz"], [2.0, 0, 0, 0]), "range"),
        (_set(["pos_enu_m"], [1.0, 2.0]), "shape"),
        (_set(["vel_enu_mps", 0], math.nan), "non_finite"),
        (_set(["schema"], "flightstack.plan"), "schema"),
        (_set(["vehicle"], "uav3"), "vehicle"),
        (_set(["stamp_s"], NOW + 10), "stamp_future"),
    ]:
        bad = copy.deepcopy(base)
        mutate(bad)
        with pytest.raises(BusMessageError) as ei:
            decode_state(dumps(bad), now_s=NOW, vehicle="uav2")
        assert ei.value.reason == reason


def test_plan_message_round_trip_and_rejections() -> None:
    from flightstack.planners.base import Plan, PlanStatus

    states = np.zeros((21, 9))
    states[:, 1] = np.linspace(0, 2, 21)
    plan = Plan(t0_s=12.0, dt_s=0.1, states=states, inputs=np.zeros((20, 4)), status=PlanStatus.CONVERGED,
                min_alpha=1.7)
    msg = PlanMessage.from_plan("uav1", plan, NOW, 4)
    back = decode_plan(encode_plan(msg), now_s=NOW)
    assert back.status == "CONVERGED" and back.min_alpha == pytest.approx(1.7)
    np.testing.assert_allclose(back.pos_enu_m, states[:, :3])
    np.testing.assert_allclose(back.t_s, 12.0 + 0.1 * np.arange(21))
    base = json.loads(encode_plan(msg))
    for mutate, reason in [
        (_set(["states"], [[0.0] * 8] * 3), "shape"),
        (_set(["states"], [[0.0] * 9] * 500), "range"),
        (_set(["dt_s"], 0.0), "range"),
        (_set(["states", 3, 2], math.inf), "non_finite"),
        (_set(["version"], 0), "version"),
    ]:
        bad = copy.deepcopy(base)
        mutate(bad)
        with pytest.raises(BusMessageError) as ei:
            decode_plan(dumps(bad), now_s=NOW)
        assert ei.value.reason == reason


def test_status_message_round_trip_and_rejections() -> None:
    msg = StatusMessage("uav1", NOW, 0, "OFFBOARD", armed=True, failsafe="", text="ok")
    back = decode_status(encode_status(msg), now_s=NOW)
    assert back == msg
    base = json.loads(encode_status(msg))
    for mutate, reason in [
        (_set(["mode"], 3), "field"),
        (_set(["mode"], "x" * 1000), "field"),
        (_set(["armed"], "yes"), "field"),
        (_set(["mode"], _DEL), "field"),
    ]:
        bad = copy.deepcopy(base)
        mutate(bad)
        with pytest.raises(BusMessageError) as ei:
            decode_status(dumps(bad), now_s=NOW)
        assert ei.value.reason == reason


def test_error_message_names_field_value_expected() -> None:
    bad = good_obstacles()
    bad["obstacles"][1]["ttl_s"] = -3.0
    with pytest.raises(BusMessageError) as ei:
        decode_obstacles(dumps(bad), now_s=NOW)
    e = ei.value
    assert (e.reason, e.field, e.value) == ("range", "obstacles[1].ttl_s", -3.0)
    assert "obstacles[1].ttl_s" in str(e) and "-3.0" in str(e) and "(0.0, 3600.0]" in e.expected


def test_snapshot_from_tracked_obstacles_encodes() -> None:
    snap = ObstacleSnapshot("uav1", NOW, 0, (TrackedObstacle("a", Polytope.box([1, 1, 1])),))
    assert decode_obstacles(encode_obstacles(snap), now_s=NOW).ids == ["a"]


def test_rejections_are_logged_with_their_reason(caplog) -> None:
    import logging

    omap = ObstacleMap("uav1", clock=lambda: NOW)
    with caplog.at_level(logging.DEBUG, logger="flightstack.bus.stats"):
        for _ in range(3):
            omap.ingest(b"{oops")
        bad = good_obstacles()
        bad["version"] = 7
        omap.ingest(dumps(bad))
    msgs = [(r.levelno, r.getMessage()) for r in caplog.records]
    assert len(msgs) == 4
    # the first rejection per reason is a warning, repeats within a second go to DEBUG (still counted)
    assert [lv for lv, _ in msgs] == [logging.WARNING, logging.DEBUG, logging.DEBUG, logging.WARNING]
    assert "(json, #1)" in msgs[0][1] and "(json, #3)" in msgs[2][1]
    assert "(version, #1)" in msgs[3][1] and "version: got 7, expected 1" in msgs[3][1]
    assert omap.counts()["rejected_by_reason"] == {"json": 3, "version": 1}

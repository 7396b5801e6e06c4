"""Zenoh sessions from config and obstacle snapshots over real loopback sessions (bounded waits)."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable

import pytest
import zenoh

from flightstack.bus import (
    BusConfigError,
    ObstacleMap,
    ObstaclePublisher,
    ObstacleSubscriber,
    check_endpoint,
    open_session,
    zenoh_config,
)
from flightstack.bus.session import zenoh_config_from_mapping
from flightstack.geometry import Polytope

pytestmark = pytest.mark.timeout(60)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0, period_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period_s)
    return pred()


def cfg_json(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


# ------------------------------------------------------------------ config
def test_config_has_explicit_endpoints_and_no_scouting() -> None:
    cfg = zenoh_config("peer", listen=["tcp/127.0.0.1:7447"], connect=["tcp/127.0.0.1:7448"])
    assert cfg_json(cfg, "mode") == "peer"
    assert cfg_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert cfg_json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7448"]
    assert cfg_json(cfg, "scouting/multicast/enabled") is False
    assert cfg_json(cfg, "scouting/gossip/enabled") is False
    # no listen given -> none at all (zenoh's default would listen on tcp/[::]:0, every interface)
    assert cfg_json(zenoh_config("peer", connect=["tcp/127.0.0.1:7448"]), "listen/endpoints") == []
    c = zenoh_config("client", connect=["tcp/[::1]:7447"])
    assert cfg_json(c, "mode") == "client"
    assert cfg_json(c, "scouting/multicast/enabled") is False


@pytest.mark.parametrize("kwargs,needle", [
    ({"listen": ["tcp/10.0.0.5:7447"]}, "non-loopback"),
    ({"connect": ["tcp/0.0.0.0:7447"]}, "non-loopback"),
    ({"listen": ["tcp/[::]:7447"]}, "non-loopback"),
    ({"connect": ["tcp/localhost:7447"]}, "IP literal"),
    ({"connect": ["tcp/drone.local:7447"]}, "IP literal"),
    ({"connect": ["serial//dev/ttyUSB0"]}, "proto"),
    ({"connect": ["tcp/127.0.0.1"]}, "<port>"),
    ({"connect": ["tcp/127.0.0.1:70000"]}, "port"),
    ({"connect": "tcp/127.0.0.1:7447"}, "single string"),
    ({"mode": "client"}, "router endpoint"),
    ({"mode": "client", "connect": ["tcp/127.0.0.1:1"], "listen": ["tcp/127.0.0.1:2"]}, "clients do not listen"),
    ({"mode": "router"}, "mode='router'"),
    ({"mode": "satellite"}, "mode"),
    ({"retry_period_init_ms": 0}, "retry_period"),
])
def test_config_rejections(kwargs: dict, needle: str) -> None:
    with pytest.raises(BusConfigError) as ei:
        zenoh_config(**kwargs)
    assert needle in str(ei.value)
    assert isinstance(ei.value, ValueError)


def test_non_loopback_only_when_allowed() -> None:
    cfg = zenoh_config(listen=["tcp/192.168.1.10:7447"], allow_non_loopback=True)
    assert cfg_json(cfg, "listen/endpoints") == ["tcp/192.168.1.10:7447"]
    assert check_endpoint("udp/127.0.0.1:9000") == "udp/127.0.0.1:9000"
    assert check_endpoint("tcp/127.0.0.1:7447#iface=lo") == "tcp/127.0.0.1:7447#iface=lo"


def test_config_from_mapping() -> None:
    cfg = zenoh_config_from_mapping({"mode": "peer", "listen": ["tcp/127.0.0.1:7447"]})
    assert cfg_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    with pytest.raises(BusConfigError, match="unknown key"):
        zenoh_config_from_mapping({"mode": "peer", "multicast": True})


# ------------------------------------------------------------------ pub/sub
def _boxes(n: int, x0: float = 0.0) -> list[Polytope]:
    return [Polytope.box([0.5, 0.5, 1.0], center=[x0 + 2.0 * i, 5.0, 1.0], name=f"box{i}") for i in range(n)]


def test_obstacles_peer_to_peer_with_rejections_and_restart() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    pub_s = open_session(zenoh_config("peer", listen=[ep]))
    sub_s = open_session(zenoh_config("peer", connect=[ep]))
    try:
        omap = ObstacleMap("uav1")
        sub = ObstacleSubscriber(sub_s, "uav1", omap)
        pub = ObstaclePublisher(pub_s, "uav1")
        assert omap.is_stale(1.0)

        def publish_until(pred: Callable[[], bool], make: Callable[[], None]) -> bool:
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                make()
                if wait_until(pred, 0.2):
                    return True
            return False

        assert publish_until(lambda: omap.snapshot is not None, lambda: pub.publish(_boxes(3), time.time()))
        snap = omap.snapshot
        assert snap.ids == ["box0", "box1", "box2"] and snap.vehicle == "uav1"
        assert omap.polytopes()[1].contains([2.0, 5.0, 1.0])
        assert not omap.is_stale(5.0)
        n_ok = omap.counts()["accepted"]

        # Garbage and invalid messages over the wire: counted, the last good map stays.
        pub.publish_raw(b"{not json")
        pub.publish_raw(json.dumps({"schema": "flightstack.obstacles", "version": 9}))
        assert wait_until(lambda: omap.counts()["rejected"] >= 2)
        assert omap.counts()["rejected_by_reason"] == {"json": 1, "version": 1}
        assert omap.snapshot is snap

        # A message for another vehicle on another key is not even delivered.
        ObstaclePublisher(pub_s, "uav2").publish(_boxes(1), time.time())

        # Publisher restarts: its session closes and a new one listens on the same endpoint.
        pub_s.close()
        pub_s = open_session(zenoh_config("peer", listen=[ep]))
        pub = ObstaclePublisher(pub_s, "uav1")
        assert publish_until(lambda: omap.snapshot is not None and len(omap.snapshot.ids) == 1,
                             lambda: pub.publish(_boxes(1, x0=10.0), time.time()))
        assert omap.snapshot.obstacles[0].polytope.contains([10.0, 5.0, 1.0])
        assert omap.counts()["accepted"] > n_ok
        assert omap.counts()["rejected"] == 2
        sub.close()
    finally:
        pub_s.close()
        sub_s.close()


def test_obstacles_through_a_router_in_client_mode() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = open_session(zenoh_config("router", listen=[ep]))
    pub_s = open_session(zenoh_config("client", connect=[ep]))
    sub_s = open_session(zenoh_config("client", connect=[ep]))
    try:
        got = []
        omap = ObstacleMap("uav7")
        ObstacleSubscriber(sub_s, "uav7", omap, on_update=got.append)
        pub = ObstaclePublisher(pub_s, "uav7")
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            pub.publish(_boxes(2), time.time(), velocities_enu_mps=[[1.0, 0, 0], [0, 0, 0]], ttl_s=[1.0, None])
            wait_until(lambda: bool(got), 0.2)
        assert got, "no snapshot through the router within 10 s"
        a, b = got[0].obstacles
        assert a.is_moving and a.ttl_s == 1.0 and not b.is_moving and b.ttl_s is None
    finally:
        for s in (pub_s, sub_s, router):
            s.close()


def test_client_without_router_fails_to_open() -> None:
    port = free_port()
    with pytest.raises(zenoh.ZError):
        open_session(zenoh_config("client", connect=[f"tcp/127.0.0.1:{port}"]))


def test_publisher_refuses_what_receivers_would_reject() -> None:
    from flightstack.bus import BusLimits, BusMessageError

    s = open_session(zenoh_config("peer"))
    try:
        pub = ObstaclePublisher(s, "uav1", limits=BusLimits(max_obstacles=2))
        same_name = [Polytope.box([1, 1, 1], name="box"), Polytope.box([1, 1, 1], [3, 0, 0], name="box")]
        with pytest.raises(BusMessageError) as ei:
            pub.publish(same_name, time.time())
        assert ei.value.reason == "duplicate_id" and ei.value.field == "obstacles[1].id"
        with pytest.raises(BusMessageError) as ei:
            pub.publish(_boxes(1), time.time(), ids=["has space"])
        assert ei.value.reason == "field"
        with pytest.raises(BusMessageError) as ei:
            pub.publish(_boxes(3), time.time())
        assert ei.value.reason == "too_many_obstacles"
        with pytest.raises(ValueError, match="velocities_enu_mps"):
            pub.publish(_boxes(2), time.time(), velocities_enu_mps=[[1, 0, 0]])
        with pytest.raises(ValueError, match="ttl_s"):
            pub.publish(_boxes(2), time.time(), ttl_s=[1.0])
        assert pub.seq == 0  # nothing was sent
        assert pub.publish(_boxes(2), time.time(), ids=["a", "b"]) == 0 and pub.seq == 1
        unnamed = [Polytope.box([1, 1, 1]), Polytope.box([1, 1, 1], [3, 0, 0])]
        assert pub.publish(unnamed, time.time()) == 1  # default ids obstacle-0, obstacle-1
    finally:
        s.close()

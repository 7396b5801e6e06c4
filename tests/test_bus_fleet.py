"""State / plan / status between vehicles over real loopback Zenoh sessions (bounded waits)."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

from flightstack.bus import FleetView, PlanPublisher, StatePublisher, StatusPublisher, open_session, zenoh_config
from flightstack.planners.base import Plan, PlanStatus

pytestmark = pytest.mark.timeout(60)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def repeat_until(pred: Callable[[], bool], action: Callable[[], None], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        action()
        for _ in range(10):
            if pred():
                return True
            time.sleep(0.02)
    return pred()


def test_two_vehicles_see_each_others_plans() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    s1 = open_session(zenoh_config("peer", listen=[ep]))
    s2 = open_session(zenoh_config("peer", connect=[ep]))
    try:
        view1 = FleetView(s1, exclude="uav1")  # uav1 watches the others
        view2 = FleetView(s2, exclude="uav2")
        st1, pl1, ss1 = StatePublisher(s1, "uav1"), PlanPublisher(s1, "uav1"), StatusPublisher(s1, "uav1")
        st2, pl2 = StatePublisher(s2, "uav2"), PlanPublisher(s2, "uav2")
        states = np.zeros((11, 9))
        states[:, 0] = np.linspace(0.0, 1.0, 11)
        plan = Plan(t0_s=3.0, dt_s=0.1, states=states, inputs=np.zeros((10, 4)), status=PlanStatus.DEADLINE,
                    min_alpha=2.5)
        q = [math.cos(0.25), 0.0, 0.0, math.sin(0.25)]

        def send() -> None:
            now = time.time()
            st1.publish([1.0, 2.0, 3.0], [0.5, 0.0, 0.0], q, now)
            pl1.publish(plan, now)
            ss1.publish("OFFBOARD", now, armed=True)
            st2.publish([-1.0, 0.0, 2.0], [0.0, 0.0, 0.0], [1, 0, 0, 0], now)
            pl2.publish(plan, now)

        assert repeat_until(lambda: "uav1" in view2.plans() and "uav1" in view2.statuses()
                            and "uav2" in view1.plans(), send)
        assert view1.vehicles() == ["uav2"]  # own messages excluded
        p = view2.plans()["uav1"]
        assert p.status == "DEADLINE" and p.min_alpha == pytest.approx(2.5)
        np.testing.assert_allclose(p.pos_enu_m[:, 0], np.linspace(0.0, 1.0, 11))
        s = view2.states()["uav1"]
        np.testing.assert_allclose(s.pos_enu_m, [1.0, 2.0, 3.0])
        np.testing.assert_allclose(s.quat_wxyz, q)
        assert view2.statuses()["uav1"].mode == "OFFBOARD" and view2.statuses()["uav1"].armed
        assert view2.age_s("uav1", "plan") < 10.0 and view2.age_s("uav9", "plan") == float("inf")

        # A malformed plan from uav1 is counted and does not replace the last good one.
        before = view2.stats.n_rejected
        pl1.publish_raw(b'{"schema": "flightstack.plan", "version": 1, "vehicle": "uav1"}')
        assert repeat_until(lambda: view2.stats.n_rejected > before, lambda: None, 5.0)
        assert view2.stats.rejected_by_reason() == {"field": 1}
        assert view2.plans()["uav1"].status == "DEADLINE"
        # A message whose vehicle field disagrees with its key is rejected.
        spoof = StatePublisher(s1, "uav3")
        st_bytes = b'{"schema":"flightstack.state","version":1,"vehicle":"uav1","stamp_s":%f,"seq":0,' \
                   b'"pos_enu_m":[0,0,0],"vel_enu_mps":[0,0,0],"quat_wxyz":[1,0,0,0]}' % time.time()
        spoof.publish_raw(st_bytes)
        assert repeat_until(lambda: view2.stats.rejected_by_reason().get("vehicle", 0) == 1, lambda: None, 5.0)
        assert "uav3" not in view2.states()
        view1.close()
        view2.close()
    finally:
        s1.close()
        s2.close()


def test_fleet_view_rejects_bad_topic_name() -> None:
    s = open_session(zenoh_config("peer"))
    try:
        with pytest.raises(ValueError, match="topics"):
            FleetView(s, topics=("obstacles",))
    finally:
        s.close()

"""The SITL harness's parts without a flight: fault parsing, the MAVLink relay (real UDP), the Zenoh hub (real
loopback sessions), the pilot's mode command as the autopilot decodes it, clock alignment and the navigation
cost."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from flightstack.geometry.robot import quadrotor_body  # noqa: E402
from flightstack.link.connection import mavlink_dialect  # noqa: E402
from flightstack.planners.base import Reference  # noqa: E402
from flightstack.sitl.faults import parse_fault  # noqa: E402
from flightstack.sitl.harness import run_sitl  # noqa: E402
from flightstack.sitl.hub import BusHub  # noqa: E402
from flightstack.sitl.processes import Child, free_port  # noqa: E402
from flightstack.sitl.relay import MavlinkRelay, mavlink_msgid, send_pilot_mode  # noqa: E402
from flightstack.sitl.result import applied_input_at, autopilot_t0_monotonic  # noqa: E402
from sim.judge import cost_weights_from_config, judge_trajectory  # noqa: E402


def test_parse_fault():
    f = parse_fault("link-loss@5:2.5")
    assert (f.kind, f.t_s, f.duration_s) == ("link-loss", 5.0, 2.5)
    assert parse_fault("sigterm@3").kind == "sigterm"
    assert parse_fault("pilot-mode@2:posctl").arg == "posctl"
    for bad, needle in [("explode@1", "KIND"), ("link-loss@x:1", "not a number"), ("link-loss@1", "duration"),
                        ("pilot-mode@1:WARP", "unknown"), ("sigterm@-1", ">= 0"), ("telemetry-freeze@1:0", "> 0")]:
        with pytest.raises(ValueError, match=needle):
            parse_fault(bad)


def _packet(name: str, *args, src: int = 1) -> bytes:
    m = mavlink_dialect()
    mav = m.MAVLink(None, srcSystem=src, srcComponent=1)
    return getattr(mav, f"{name}_encode")(*args).pack(mav)


def test_mavlink_msgid():
    hb = _packet("heartbeat", 2, 12, 0, 0, 4)
    lp = _packet("local_position_ned", 0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    assert mavlink_msgid(hb) == 0 and mavlink_msgid(lp) == 32
    assert mavlink_msgid(b"hello world") is None and mavlink_msgid(b"") is None


def _recv_all(sock: socket.socket, wait_s: float = 0.3) -> list[bytes]:
    out = []
    sock.settimeout(wait_s)
    try:
        while True:
            out.append(sock.recvfrom(4096)[0])
    except TimeoutError:
        pass
    return out


def test_relay_pass_drop_freeze_over_real_udp():
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ob = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ob.bind(("127.0.0.1", 0))
    relay = MavlinkRelay(ap.getsockname()[1], ob.getsockname()[1])
    relay.start()
    try:
        hb = _packet("heartbeat", 2, 12, 0, 0, 4)
        lp = _packet("local_position_ned", 0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
        to_relay = ("127.0.0.1", relay.autopilot_side_port)
        ap.sendto(hb, to_relay)
        ap.sendto(lp, to_relay)
        got = _recv_all(ob)
        assert got == [hb, lp]
        # the onboard answers the relay's address; it reaches the autopilot's port
        ob.sendto(b"\xfdsetpoint", ("127.0.0.1", relay.o_sock.getsockname()[1]))
        assert _recv_all(ap) == [b"\xfdsetpoint"]
        relay.down = "freeze"
        ap.sendto(lp, to_relay)
        ap.sendto(hb, to_relay)
        assert _recv_all(ob) == [hb]
        # stale: the same bytes as before (old values, old time_boot_ms) keep arriving
        relay.down = "pass"
        ap.sendto(lp, to_relay)
        _recv_all(ob, 0.2)
        relay.down = "stale"
        lp2 = _packet("local_position_ned", 500, 9.0, 9.0, 9.0, 0.0, 0.0, 0.0)
        ap.sendto(lp2, to_relay)
        ap.sendto(hb, to_relay)
        assert _recv_all(ob) == [lp, hb]
        assert relay.counts["down_replayed"] == 1
        relay.down = "pass"
        ap.sendto(lp2, to_relay)
        assert _recv_all(ob) == [lp2]
        relay.down, relay.up = "drop", "drop"
        ap.sendto(hb, to_relay)
        ob.sendto(b"\xfdx", ("127.0.0.1", relay.o_sock.getsockname()[1]))
        assert _recv_all(ob, 0.2) == [] and _recv_all(ap, 0.2) == []
        assert relay.counts["down_dropped"] == 2 and relay.counts["up_dropped"] == 1
    finally:
        relay.stop()
        ap.close()
        ob.close()


def test_pilot_mode_command_is_a_valid_do_set_mode():
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    try:
        send_pilot_mode(ap.getsockname()[1], "POSCTL")
        data = _recv_all(ap)[0]
        m = mavlink_dialect()
        msg = m.MAVLink(None).parse_char(data)
        assert msg.get_type() == "COMMAND_LONG" and msg.command == 176 and msg.get_srcSystem() == 255
        assert (msg.param1, msg.param2, msg.param3) == (1.0, 3.0, 0.0)  # custom mode, PX4 main mode POSCTL
    finally:
        ap.close()


def test_free_port_is_bindable():
    p = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", p))


def test_clock_alignment_sources():
    assert autopilot_t0_monotonic({"monotonic_start_s": 5.0}, {}) == (5.0, "monotonic_start_s")
    assert autopilot_t0_monotonic({}, {"autopilot_boot_monotonic_s": 7.5})[0] == 7.5
    ap = {"events": [{"t_s": 3.0, "event": "armed"}]}
    ob = {"commands": [{"t": 103.02, "cmd": ["arm"], "result": "ACCEPTED"}]}
    t0, src = autopilot_t0_monotonic(ap, ob)
    assert math.isclose(t0, 100.02) and src == "arm-ack"
    assert autopilot_t0_monotonic({}, {}) == (None, "unknown")


def test_navigation_cost_zero_on_the_reference_and_grows_with_error():
    """SITL's judgement of the cost (sim.judge on the autopilot's clock, the applied plans' first inputs)."""
    t = np.linspace(0, 4, 401)
    ref = Reference(t_s=t, pos_enu_m=np.stack([0 * t, t, 1 + 0 * t], 1),
                    vel_enu_mps=np.stack([0 * t, 1 + 0 * t, 0 * t], 1), yaw_rad=0 * t)
    w = cost_weights_from_config(None)
    t_ap = t + 10.0  # the autopilot's clock runs 10 s ahead of mission time
    pos = ref.pos_enu_m.copy()
    vel = ref.vel_enu_mps.copy()
    quat = np.tile([1.0, 0, 0, 0], (len(t), 1))

    def cost(p: np.ndarray, records: list[dict]) -> tuple[float, float]:
        v = judge_trajectory(t_ap, p, quat, vel, parts=quadrotor_body(), obstacles=[], goal_enu_m=[50.0, 50, 50],
                             goal_tolerance_m=0.5, reference=ref, weights=w, track_t0_s=10.0, cost_until_s=3.0,
                             input_at=applied_input_at(records, w["u_hover"]))
        assert v.outcome == "timeout" and v.nav_time_s is None
        return v.cost_state, v.cost_input

    hover = [{"t_mission_s": 0.0, "applied": True, "u0": list(w["u_hover"])}]
    cs, cu = cost(pos, hover)
    assert cs < 1e-9 and cu < 1e-12
    cs2, _ = cost(pos + np.array([0.5, 0, 0]), hover)
    n_steps = 31  # 0.0, 0.1, ..., 3.0
    assert math.isclose(cs2, n_steps * w["Q_s"][0] * 0.25, rel_tol=1e-9)
    tilt = [{"t_mission_s": 1.0, "applied": True, "u0": [0.1, 0.0, 0.0, float(w["u_hover"][3])]}]
    _, cu3 = cost(pos, tilt)
    assert math.isclose(cu3, 21 * w["Q_u"][0] * 0.01, rel_tol=1e-9)  # from t = 1.0 on: 21 steps


def _wait_for(pred, timeout_s: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_bus_hub_counts_peers_and_serves_an_outside_client():
    """Peers connected to the hub are counted; a client joining the hub's endpoint hears them and can publish."""
    from flightstack.bus import ObstaclePublisher, StatePublisher, open_session, zenoh_config
    from flightstack.geometry import Polytope
    from sim.truth import TruthPublisher

    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    hub = BusHub(ep, "uav1")
    peer = open_session(zenoh_config("peer", connect=[ep]))
    client = open_session(zenoh_config("client", connect=[ep]))
    heard = []
    try:
        sub = client.declare_subscriber("flightstack/uav1/obstacles", lambda s: heard.append(s))
        box = Polytope.box((1.0, 0.2, 1.0), center=(0.0, 5.0, 1.0), name="wall")
        obs_pub, state_pub = ObstaclePublisher(peer, "uav1"), StatePublisher(peer, "uav1")
        truth_pub = TruthPublisher(peer, "uav1")
        time.sleep(0.5)  # declarations propagate
        for _ in range(5):
            now = time.time()
            obs_pub.publish([box], stamp_s=now, ids=["wall"])
            truth_pub.publish([0, 0, 1.0], [0, 0, 0], [1, 0, 0, 0], now)
            state_pub.publish([0, 0, 1.0], [0, 0, 0], [1, 0, 0, 0], now)
            time.sleep(0.05)
        assert _wait_for(lambda: hub.counts()["snapshots"] == 5 and hub.counts()["state"] == 5
                         and hub.counts()["truth"] == 5), hub.counts()
        assert hub.counts()["obstacle_ids"] == ["wall"] and hub.counts()["max_obstacles"] == 1
        assert _wait_for(lambda: len(heard) == 5), len(heard)  # the router forwards peer -> client
        # and client -> hub: an outside tool publishing obstacles reaches the session
        ObstaclePublisher(client, "uav1").publish([box], stamp_s=time.time() + 0.01, ids=["wall"])
        assert _wait_for(lambda: hub.counts()["snapshots"] == 6), hub.counts()
        sub.undeclare()
    finally:
        client.close()
        peer.close()
        hub.close()


def test_bus_hub_busy_port_and_bad_port_are_clear_errors(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    hub = BusHub(ep, "uav1")
    try:
        with pytest.raises(ValueError, match="--zenoh-port: cannot listen on"):
            BusHub(ep, "uav1")
    finally:
        hub.close()
    with pytest.raises(ValueError, match="--zenoh-port: got 70000"):
        run_sitl("wall", 0, planner="scale_admm", planner_options={}, overrides={}, faults=[], work=tmp_path,
                 timeout_s=5.0, autopilot_args=[], zenoh_port=70000)


@pytest.mark.parametrize("item", ["reference_lead_s=null", "Q_terminal=[1, null]", "x={\"a\": null}"])
def test_a_null_planner_option_is_a_clear_cli_error(item, capsys):
    """The onboard config is TOML (no null): a JSON null used to be written as invalid TOML and the onboard process
    refused its config after start-up; now the CLI rejects it, naming the item."""
    from flightstack.commands.sitl import _kv

    with pytest.raises(ValueError, match=r"--planner-option .*null is not allowed .*TOML"):
        _kv([item], "--planner-option")
    assert _kv(["reference_lead_s=1e9", "name=abc"], "--planner-option") == {"reference_lead_s": 1e9, "name": "abc"}


def _alive(pid: int) -> bool:
    """A live process (a zombie, exited but not yet reaped by its parent, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("stubborn", [False, True])
def test_child_stop_reaches_the_processes_it_started(tmp_path, stubborn):
    """terminate() and the kill after wait()'s timeout signal the child's process group, not only the child: a
    grandchild (here a sleep the shell started) stops too. ``stubborn`` ignores SIGTERM, so wait() has to kill."""
    trap = "trap '' TERM; " if stubborn else ""
    script = f"{trap}sleep 300 & echo grandchild $!; wait"
    c = Child("probe", ["bash", "-c", script], dict(os.environ), tmp_path / "probe.log")
    grandchild = None
    for _ in range(100):  # bounded: up to 5 s for the shell to start its sleep
        text = (tmp_path / "probe.log").read_text() if (tmp_path / "probe.log").exists() else ""
        if "grandchild" in text:
            grandchild = int(text.split("grandchild", 1)[1].split()[0])
            break
        time.sleep(0.05)
    assert grandchild is not None and _alive(grandchild)
    c.terminate()
    rc = c.wait(0.5 if stubborn else 10.0)
    assert rc != 0
    for _ in range(100):  # the grandchild is re-parented when the shell dies; give init time to reap it
        if not _alive(grandchild):
            break
        time.sleep(0.05)
    assert not _alive(grandchild)


def test_sitl_flies_the_deployed_config_but_for_its_own_keys(tmp_path):
    """SITL's onboard config is deploy/jetson/flightstack.toml with only the keys a SITL run must set (link,
    Zenoh endpoints, mission, record paths, vehicle) and the user's planner options changed."""
    import tomllib

    from flightstack.onboard.config import load_config
    from flightstack.sitl.onboard_config import (
        DEPLOYED_CONFIG,
        SITL_KEYS,
        sitl_sections,
        write_checked_onboard_config,
    )

    deployed = load_config(DEPLOYED_CONFIG).to_dict()
    kw = dict(vehicle="uav1", link_url="udpin://127.0.0.1:14999", autopilot="px4", start="auto", takeoff_alt_m=1.0,
              goal_tolerance_m=0.5, planner="scale_admm", connect=["tcp/127.0.0.1:7447"], listen=[])
    write_checked_onboard_config(tmp_path / "onboard.toml", sitl_sections(planner_options={}, **kw), {})
    flown = tomllib.loads((tmp_path / "onboard.toml").read_text())
    assert flown["planner"]["options"] == deployed["planner"]["options"]
    changed = {f"{sec}.{k}" for sec, table in deployed.items() for k, v in table.items() if flown[sec][k] != v}
    assert changed <= set(SITL_KEYS), changed - set(SITL_KEYS)
    # the user's options update the deployed ones; --set comes last; a null is a clear error naming the key
    s = sitl_sections(planner_options={"budget_s": 0.05}, **kw)
    assert s["planner"]["options"] == {**deployed["planner"]["options"], "budget_s": 0.05}
    write_checked_onboard_config(tmp_path / "b.toml", s, {"timing.preoffboard_s": 1.5})
    assert tomllib.loads((tmp_path / "b.toml").read_text())["timing"]["preoffboard_s"] == 1.5
    with pytest.raises(ValueError, match=r"planner.options: TOML has no null"):
        write_checked_onboard_config(tmp_path / "c.toml", sitl_sections(planner_options={}, **kw),
                                     {"planner.options": {"reference_lead_s": None}})

"""flightstack.link.connection: URL validation and a real MAVLink 2 exchange over loopback UDP."""

from __future__ import annotations

import time

import pytest

from flightstack.link.connection import LinkClosedError, LinkUrl, LinkUrlError, MavlinkConnection, parse_url


def test_parse_valid_urls():
    assert parse_url("udpin://127.0.0.1:14540") == LinkUrl("udpin", host="127.0.0.1", port=14540)
    assert parse_url("udpout://127.0.0.1:14580").mavutil_device() == "udpout:127.0.0.1:14580"
    s = parse_url("serial:///dev/ttyTHS1:921600")
    assert (s.scheme, s.device, s.baud) == ("serial", "/dev/ttyTHS1", 921600)
    assert str(s) == "serial:///dev/ttyTHS1:921600"
    assert parse_url("udpin://10.0.0.2:14540", allow_non_loopback=True).host == "10.0.0.2"
    assert parse_url("udpin://127.0.0.5:14540").host == "127.0.0.5"


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("udp://127.0.0.1:14540", "expected udpin"),
        ("udpin://127.0.0.1", "HOST:PORT"),
        ("udpin://127.0.0.1:0", "port 0"),
        ("udpin://127.0.0.1:70000", "port 70000"),
        ("udpin://localhost:14540", "IPv4 address"),
        ("udpin://192.168.1.5:14540", "not loopback"),
        ("udpin://0.0.0.0:14540", "not loopback"),
        ("udpout://255.255.255.255:14550", "broadcast"),
        ("udpout://224.0.0.1:14550", "broadcast"),
        ("serial://ttyUSB0:57600", "serial:///dev"),
        ("serial:///dev/ttyUSB0:12345", "baud 12345"),
        (42, "expected a string"),
    ],
)
def test_parse_rejects(url, match):
    with pytest.raises(LinkUrlError, match=match):
        parse_url(url)


def test_serial_needs_pyserial_or_device():
    with pytest.raises((LinkUrlError, OSError)):
        MavlinkConnection("serial:///dev/does-not-exist:57600")


def _recv_type(conn, mtype, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv(timeout_s=0.1)
        if m is not None and m.get_type() == mtype:
            return m
    return None


def test_udpin_udpout_exchange_mavlink2(free_udp_port):
    with MavlinkConnection(f"udpin://127.0.0.1:{free_udp_port}", source_system=1, source_component=1) as server, \
            MavlinkConnection(f"udpout://127.0.0.1:{free_udp_port}", source_system=1, source_component=191) as cl:
        cl.send("heartbeat", 18, 8, 0, 0, 4)
        hb = _recv_type(server, "HEARTBEAT")
        assert hb is not None and hb.get_srcComponent() == 191
        assert hb.get_header().mlen is not None and server.mavfile.mavlink20()
        # the server answers the sender
        server.send("timesync", 0, 77)
        ts = _recv_type(cl, "TIMESYNC")
        assert ts is not None and ts.ts1 == 77 and ts.get_srcComponent() == 1
        assert cl.local_port > 0 and server.n_received >= 1
        with pytest.raises(ValueError, match="unknown MAVLink message"):
            cl.send("no_such_message")
    with pytest.raises(LinkClosedError):
        server.recv(0.0)


def test_udpin_peer_sends_before_hearing(free_udp_port):
    """The mock autopilot's pattern: bind one port and send to a fixed peer port before anyone talks."""
    with MavlinkConnection(f"udpin://127.0.0.1:{free_udp_port}") as listener:
        import socket

        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        peer_port = s.getsockname()[1]
        s.close()
        with MavlinkConnection(f"udpin://127.0.0.1:{peer_port}", peer=("127.0.0.1", free_udp_port)) as talker:
            talker.send("heartbeat", 2, 12, 0, 0, 3)
            assert _recv_type(listener, "HEARTBEAT") is not None
        with pytest.raises(LinkUrlError, match="not loopback"):
            MavlinkConnection(f"udpin://127.0.0.1:{peer_port}", peer=("10.1.2.3", 5))

"""sd_notify against a real unix datagram socket (filesystem path and abstract namespace)."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from flightstack.onboard.sdnotify import SdNotifier


def _recv_all(sock: socket.socket) -> list[str]:
    out = []
    sock.settimeout(1.0)
    try:
        out.append(sock.recv(4096).decode())
        sock.settimeout(0.05)
        while True:
            out.append(sock.recv(4096).decode())
    except (TimeoutError, BlockingIOError):
        pass
    return out


@pytest.fixture
def path_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    yield s, path
    s.close()


def test_ready_status_watchdog_stopping_on_a_path_socket(path_socket):
    sock, path = path_socket
    n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_s == 2.0
    assert n.ready("phase WAIT_LINK")
    assert n.watchdog()
    assert not n.watchdog()  # rate-limited to watchdog_s / 4
    assert n.watchdog(force=True)
    assert n.status("phase TRACK")
    assert n.stopping("bye")
    msgs = _recv_all(sock)
    assert msgs == ["READY=1\nSTATUS=phase WAIT_LINK", "WATCHDOG=1", "WATCHDOG=1", "STATUS=phase TRACK",
                    "STOPPING=1\nSTATUS=bye"]
    assert n.n_sent == 5 and n.n_errors == 0
    n.close()


def test_abstract_namespace_socket():
    name = f"flightstack-test-{uuid.uuid4().hex}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    try:
        n = SdNotifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert _recv_all(s) == ["READY=1"]
    finally:
        s.close()


def test_disabled_without_socket_and_errors_are_counted(tmp_path):
    n = SdNotifier({})
    assert not n.enabled and not n.ready() and not n.watchdog()
    assert not SdNotifier({"NOTIFY_SOCKET": "relative"}).enabled
    assert not SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "x")}, enabled=False).enabled
    # a socket path nobody listens on: send fails, counted, never raised
    gone = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody.sock")})
    assert not gone.ready() and gone.n_errors == 1
    # watchdog of another process (WATCHDOG_PID mismatch) is not ours
    assert SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"}).watchdog_s is None
    assert SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "abc"}).watchdog_s is None

"""Shared test fixtures: an isolated HOME (rerun and MAVSDK write there) and free loopback ports."""

from __future__ import annotations

import socket

import pytest


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path_factory, monkeypatch):
    home = tmp_path_factory.mktemp("home")
    for var, sub in (("HOME", ""), ("XDG_CONFIG_HOME", ".config"), ("XDG_DATA_HOME", ".local/share"),
                     ("XDG_CACHE_HOME", ".cache")):
        path = home / sub
        path.mkdir(parents=True, exist_ok=True)
        monkeypatch.setenv(var, str(path))
    yield home


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def free_udp_port() -> int:
    return _free_port(socket.SOCK_DGRAM)


@pytest.fixture
def free_tcp_port() -> int:
    return _free_port(socket.SOCK_STREAM)


@pytest.fixture(params=["auto", "torch"])
def cpu_path(request, monkeypatch):
    """Runs a test on both CPU Lemke paths: 'auto' (the compiled kernel where available: LCP build, Lemke,
    recovery, certificate) and the batched torch path (what CUDA runs), forced by marking the kernel unavailable.
    Tests named test_kernel_* choose their backends themselves and run once. Used by test_lcp and test_dual_qp."""
    if request.param == "torch":
        if request.node.name.startswith("test_kernel"):
            pytest.skip("compares the backends explicitly; runs once")
        from flightstack.solvers import lcp as lcp_mod

        monkeypatch.setattr(lcp_mod, "_kernel_state", {"error": "forced batched torch path (test)"})
    return request.param


@pytest.fixture
def headless_cli_env(tmp_path):
    """Environment for a CLI child process: a private HOME/XDG under tmp_path (as the SITL children get) and no
    display (headless)."""
    from flightstack.sitl.processes import child_env

    env = child_env(tmp_path / "home")
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env

"""Zenoh sessions from explicit configuration: loopback endpoints, no scouting.

Every session in flightstack comes from :func:`zenoh_config` (never the zenoh default configuration, which
listen on all interfaces and scout by multicast). Endpoints must name an IP literal; non-loopback
addresses are refused unless ``allow_non_loopback=True``. Multicast and gossip scouting are always off,
so peers only meet through the ``listen`` / ``connect`` endpoints given. ``connect`` endpoints are
retried forever (peer/router) with a short back-off, so a subscriber reconnects when the publisher's
process restarts on the same endpoint.
"""

from __future__ import annotations

import ipaddress
import json
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import zenoh

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
PROTOCOLS = ("tcp", "udp")


class BusConfigError(ValueError):
    """Invalid bus/session configuration (names the field, the value and what was expected)."""


def check_endpoint(endpoint: str, *, allow_non_loopback: bool = False, field: str = "endpoint") -> str:
    """Validate ``<proto>/<ip>:<port>`` (optional ``?..``/``#..`` suffixes); returns it unchanged.

    Raises:
        BusConfigError: unknown protocol, not an IP literal, non-loopback (unless allowed), bad port.
    """
    if not isinstance(endpoint, str):
        raise BusConfigError(f"{field}: got {endpoint!r}, expected a string like 'tcp/127.0.0.1:7447'")
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in PROTOCOLS:
        raise BusConfigError(f"{field}: got {endpoint!r}, expected '<proto>/<ip>:<port>' with proto in {PROTOCOLS}")
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    host, sep, port_s = addr.rpartition(":")
    if not sep:
        raise BusConfigError(f"{field}: got {endpoint!r}, expected '<ip>:<port>' after '{proto}/'")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise BusConfigError(
            f"{field}: got host {host!r} in {endpoint!r}, expected an IP literal (e.g. 127.0.0.1)") from None
    if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise BusConfigError(f"{field}: got port {port_s!r} in {endpoint!r}, expected 0..65535")
    if not ip.is_loopback and not allow_non_loopback:
        raise BusConfigError(
            f"{field}: got non-loopback address {host} in {endpoint!r}, expected 127.0.0.1/::1 "
            "(pass allow_non_loopback=True to use other interfaces)")
    return endpoint


def zenoh_config(
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    allow_non_loopback: bool = False,
    retry_period_init_ms: int = 100,
    retry_period_max_ms: int = 1000,
) -> zenoh.Config:
    """A ``zenoh.Config`` with explicit endpoints and multicast + gossip scouting disabled.

    Args:
        mode: ``"peer"`` (default), ``"client"`` (needs ``connect`` to a router, no ``listen``) or
            ``"router"`` (needs ``listen``).
        listen: endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]``.
        connect: endpoints to connect to (retried with back-off from ``retry_period_init_ms`` to
            ``retry_period_max_ms``; peers and routers retry forever, clients fail at open).
        allow_non_loopback: accept endpoints that are not on 127.0.0.0/8 or ::1.

    Raises:
        BusConfigError: bad mode, endpoint, or combination (e.g. a client with nothing to connect to).
    """
    if mode not in MODES:
        raise BusConfigError(f"mode: got {mode!r}, expected one of {MODES}")
    if isinstance(listen, str) or isinstance(connect, str):
        raise BusConfigError("listen/connect: expected a list of endpoint strings, got a single string")
    listen = [check_endpoint(e, allow_non_loopback=allow_non_loopback, field="listen") for e in listen]
    connect = [check_endpoint(e, allow_non_loopback=allow_non_loopback, field="connect") for e in connect]
    if mode == "client":
        if not connect:
            raise BusConfigError("connect: got [], expected at least one router endpoint for mode='client'")
        if listen:
            raise BusConfigError(f"listen: got {listen}, expected [] for mode='client' (clients do not listen)")
    if mode == "router" and not listen:
        raise BusConfigError("listen: got [], expected at least one endpoint for mode='router'")
    if not (0 < retry_period_init_ms <= retry_period_max_ms):
        raise BusConfigError(
            f"retry_period_init_ms/retry_period_max_ms: got {retry_period_init_ms}/{retry_period_max_ms}, "
            "expected 0 < init <= max")
    # The whole configuration in one document: explicit endpoints, no scouting of any kind.
    document = {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {
            "endpoints": connect,
            "retry": {
                "period_init_ms": int(retry_period_init_ms),
                "period_max_ms": int(retry_period_max_ms),
                "period_increase_factor": 2,
            },
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    cfg = zenoh.Config.from_json5(json.dumps(document))
    return cfg


def zenoh_config_from_mapping(cfg: Mapping[str, Any]) -> zenoh.Config:
    """Build from a config-file table, e.g. ``{"mode": "peer", "listen": [...], "connect": [...]}``.

    Accepted keys: the keyword arguments of :func:`zenoh_config`; unknown keys raise BusConfigError.
    """
    allowed = {"mode", "listen", "connect", "allow_non_loopback", "retry_period_init_ms", "retry_period_max_ms"}
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise BusConfigError(f"bus config: unknown key(s) {unknown}, expected a subset of {sorted(allowed)}")
    return zenoh_config(**dict(cfg))


def open_session(config: zenoh.Config | None = None, **kwargs: Any) -> zenoh.Session:
    """Open a Zenoh session from ``config`` or from ``zenoh_config(**kwargs)``."""
    if config is None:
        config = zenoh_config(**kwargs)
    elif kwargs:
        raise BusConfigError("open_session: pass either a zenoh.Config or keyword arguments, not both")
    return zenoh.open(config)


def sample_encoding(sample: Any) -> str | None:
    """The encoding of a Zenoh sample as a string (None if absent)."""
    enc = getattr(sample, "encoding", None)
    return None if enc is None else str(enc)

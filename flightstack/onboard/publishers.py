"""The onboard process on the bus: its Zenoh session; its state, plans and status on ``flightstack/<vehicle>/``."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from flightstack.onboard.config import OnboardConfig
from flightstack.types import Plan

logger = logging.getLogger(__name__)


def open_bus_session(cfg: OnboardConfig) -> Any:
    """A Zenoh session on the ``[obstacles]`` endpoints (flightstack.bus: loopback, no scouting)."""
    from flightstack.bus import open_session, zenoh_config

    return open_session(zenoh_config(listen=list(cfg.obstacles.listen), connect=list(cfg.obstacles.connect)))


class BusPublishers:
    """State / plan / status on ``flightstack/<vehicle>/...``; a failed put is counted, never raised."""

    def __init__(self, session: Any, vehicle: str) -> None:
        from flightstack.bus import PlanPublisher, StatePublisher, StatusPublisher

        self.state = StatePublisher(session, vehicle)
        self.plan = PlanPublisher(session, vehicle)
        self.status = StatusPublisher(session, vehicle)
        self.n_errors = 0
        self.n_sent = 0

    def _do(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> None:
        try:
            fn(*args, **kw)
            self.n_sent += 1
        except Exception as exc:  # noqa: BLE001 - telemetry to the ground is never worth the flight
            self.n_errors += 1
            if self.n_errors <= 3 or self.n_errors % 100 == 0:
                logger.warning("bus publish failed (%d so far): %s", self.n_errors, exc)

    def publish_state(self, tel: Any) -> None:
        if np.all(np.isfinite(tel.pos_enu_m)) and np.all(np.isfinite(tel.quat_wxyz)):
            self._do(self.state.publish, tel.pos_enu_m, np.nan_to_num(tel.vel_enu_mps), tel.quat_wxyz, time.time())

    def publish_plan(self, plan: Plan, stamp_s: float | None = None) -> None:
        """``stamp_s``: bus (wall) time of ``plan.states[0]`` (default now); fleet peers place the plan by it."""
        self._do(self.plan.publish, plan, time.time() if stamp_s is None else stamp_s)

    def publish_status(self, phase: str, armed: bool, fault: str, text: str) -> None:
        self._do(self.status.publish, phase, time.time(), armed=armed, failsafe="" if fault == "none" else fault,
                 text=text)

    def close(self) -> None:
        for p in (self.state, self.plan, self.status):
            with contextlib.suppress(Exception):
                p.close()

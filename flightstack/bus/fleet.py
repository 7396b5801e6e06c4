"""State, plan and status messages between vehicles of a fleet.

Each vehicle publishes on ``flightstack/<vehicle>/state|plan|status``; a :class:`FleetView` subscribes to
``flightstack/*/<topic>`` and keeps the latest validated message per vehicle and topic, so every vehicle
sees the others' plans. Rejected messages are counted per reason (``FleetView.stats``) and never
replace the last good one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import zenoh

from flightstack.bus.schema import (
    DECODERS,
    PlanMessage,
    StateMessage,
    StatusMessage,
    encode_plan,
    encode_state,
    encode_status,
    key_for,
    vehicle_from_key,
)
from flightstack.bus.session import sample_encoding
from flightstack.bus.stats import MessageStats
from flightstack.bus.validate import BusLimits, BusMessageError, check_encoding

log = logging.getLogger(__name__)


class _Publisher:
    def __init__(self, session: Any, vehicle: str, topic: str) -> None:
        self.vehicle = vehicle
        self.key = key_for(vehicle, topic)
        self.seq = 0
        self._pub = session.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _put(self, payload: bytes) -> int:
        self._pub.put(payload)
        seq = self.seq
        self.seq += 1
        return seq

    def publish_raw(self, payload: bytes | str) -> None:
        """Put a payload as-is (tests and tools; receivers validate it)."""
        self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class StatePublisher(_Publisher):
    """Publishes :class:`StateMessage` on ``flightstack/<vehicle>/state``."""

    def __init__(self, session: Any, vehicle: str) -> None:
        super().__init__(session, vehicle, "state")

    def publish(self, pos_enu_m: Sequence[float], vel_enu_mps: Sequence[float], quat_wxyz: Sequence[float],
                stamp_s: float, *, omega_flu_radps: Sequence[float] | None = None) -> int:
        """Publish one state; returns its sequence number."""
        msg = StateMessage(self.vehicle, float(stamp_s), self.seq, np.asarray(pos_enu_m, float),
                           np.asarray(vel_enu_mps, float), np.asarray(quat_wxyz, float),
                           None if omega_flu_radps is None else np.asarray(omega_flu_radps, float))
        return self._put(encode_state(msg))


class PlanPublisher(_Publisher):
    """Publishes plans on ``flightstack/<vehicle>/plan``."""

    def __init__(self, session: Any, vehicle: str) -> None:
        super().__init__(session, vehicle, "plan")

    def publish(self, plan: Any, stamp_s: float) -> int:
        """Publish a :class:`flightstack.types.Plan` (or a :class:`PlanMessage`); returns the seq."""
        if isinstance(plan, PlanMessage):
            msg = PlanMessage(self.vehicle, float(stamp_s), self.seq, plan.t0_s, plan.dt_s, plan.states,
                              plan.status, plan.min_alpha)
        else:
            msg = PlanMessage.from_plan(self.vehicle, plan, stamp_s, self.seq)
        return self._put(encode_plan(msg))


class StatusPublisher(_Publisher):
    """Publishes :class:`StatusMessage` on ``flightstack/<vehicle>/status``."""

    def __init__(self, session: Any, vehicle: str) -> None:
        super().__init__(session, vehicle, "status")

    def publish(self, mode: str, stamp_s: float, *, armed: bool = False, failsafe: str = "", text: str = "") -> int:
        return self._put(encode_status(StatusMessage(self.vehicle, float(stamp_s), self.seq, mode, armed,
                                                     failsafe, text)))


class FleetView:
    """Latest validated state / plan / status of every vehicle seen on the bus.

    Args:
        session: an open Zenoh session.
        topics: which of ``("state", "plan", "status")`` to subscribe to.
        exclude: a vehicle name to ignore (normally our own).
        limits, clock, check_stamps: as for :class:`flightstack.bus.obstacles.ObstacleMap`.
        on_message: optional callback ``(topic, message)`` after each accepted message.
    """

    def __init__(self, session: Any, *, topics: Sequence[str] = ("state", "plan", "status"),
                 exclude: str | None = None, limits: BusLimits | None = None,
                 clock: Callable[[], float] = time.time, check_stamps: bool = True,
                 on_message: Callable[[str, Any], None] | None = None) -> None:
        for t in topics:
            if t not in ("state", "plan", "status"):
                raise ValueError(f"topics: got {t!r}, expected 'state', 'plan' or 'status'")
        self.exclude = exclude
        self.limits = limits or BusLimits()
        self._clock = clock
        self._check_stamps = check_stamps
        self._on_message = on_message
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, str], tuple[Any, float]] = {}
        self.stats = MessageStats("FleetView")
        self._subs = [session.declare_subscriber(key_for("*", t), self._make_callback(t)) for t in topics]

    def _make_callback(self, topic: str) -> Callable[[Any], None]:
        def callback(sample: Any) -> None:
            key = str(sample.key_expr)
            try:
                self.ingest(topic, sample.payload.to_bytes(), key=key, encoding=sample_encoding(sample))
            except Exception:  # never let an exception escape into the Zenoh runtime
                log.exception("FleetView: unexpected error handling a sample on %r", key)

        return callback

    def ingest(self, topic: str, payload: bytes | str, *, key: str, encoding: str | None = None) -> Any | None:
        """Validate and store one message received on ``key``; returns it or None (rejected). Never raises
        BusMessageError."""
        vehicle = vehicle_from_key(key)
        if vehicle is not None and vehicle == self.exclude:
            return None
        try:
            if vehicle is None:
                raise BusMessageError("vehicle", "key", key, "flightstack/<vehicle>/<topic>")
            check_encoding(encoding)
            now = self._clock() if self._check_stamps else None
            msg = DECODERS[topic](payload, limits=self.limits, now_s=now, vehicle=vehicle)
            with self._lock:
                prev = self._latest.get((vehicle, topic))
                if prev is not None and msg.stamp_s < prev[0].stamp_s:
                    raise BusMessageError("out_of_order", "stamp_s", msg.stamp_s,
                                          f">= the last accepted stamp {prev[0].stamp_s}")
                self._latest[(vehicle, topic)] = (msg, time.monotonic())
        except BusMessageError as err:
            self.stats.rejected(err, key)
            return None
        self.stats.accepted()
        if self._on_message is not None:
            self._on_message(topic, msg)
        return msg

    def _by_topic(self, topic: str) -> dict[str, Any]:
        with self._lock:
            return {v: m for (v, t), (m, _) in self._latest.items() if t == topic}

    def states(self) -> dict[str, StateMessage]:
        return self._by_topic("state")

    def plans(self) -> dict[str, PlanMessage]:
        return self._by_topic("plan")

    def statuses(self) -> dict[str, StatusMessage]:
        return self._by_topic("status")

    def vehicles(self) -> list[str]:
        with self._lock:
            return sorted({v for v, _ in self._latest})

    def age_s(self, vehicle: str, topic: str) -> float:
        """Seconds (monotonic) since the last accepted ``topic`` message of ``vehicle``; inf if none."""
        with self._lock:
            item = self._latest.get((vehicle, topic))
        return float("inf") if item is None else time.monotonic() - item[1]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()

    def __enter__(self) -> FleetView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

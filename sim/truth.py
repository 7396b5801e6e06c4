"""Ground-truth feed of the simulated plant over Zenoh (simulation only; never used onboard).

Key ``flightstack/<vehicle>/sim/truth``. Payload: the bus's :class:`flightstack.bus.StateMessage`
(schema ``flightstack.state``, version 1, encoded/validated by ``encode_state`` / ``decode_state``):
``pos_enu_m``, ``vel_enu_mps``, ``quat_wxyz`` (body FLU -> world ENU), ``omega_flu_radps``, ``stamp_s`` =
``time.time()`` when the plant state was read. The key, not the schema, says it is ground truth; the key
is outside ``flightstack/*/state`` so fleet views never mistake truth for an estimate.

Producer side (in the mock autopilot process)::

    feed = attach_truth_publisher(autopilot, session, "uav1", rate_hz=50)   # reads autopilot.plant.state
    ...
    feed.close()

Consumer side (simulated perception, test harnesses)::

    sub = TruthSubscriber(session, "uav1")
    msg = sub.wait(timeout_s=2.0)      # latest StateMessage or None
    sub.age_s()                        # seconds (monotonic) since the latest accepted message

Thread safety of :func:`attach_truth_publisher`: the autopilot's ``run()`` loop owns the plant; the feed's
thread only reads ``plant.state`` (which copies the arrays). ``RotorpyPlant`` replaces its state dict whole
at the end of every step, so one read can at worst mix two consecutive plant steps (``1/rate_hz`` apart);
the feed reads twice and accepts only two identical reads (retrying a few times), so a published state
is one plant step's.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from flightstack.bus.schema import StateMessage, decode_state, encode_state, vehicle_from_key
from flightstack.bus.session import sample_encoding
from flightstack.bus.stats import MessageStats
from flightstack.bus.validate import BusLimits, BusMessageError, check_encoding, get_name

log = logging.getLogger(__name__)

__all__ = [
    "TruthConfigError",
    "TruthFeed",
    "TruthPublisher",
    "TruthSubscriber",
    "add_truth_arguments",
    "attach_truth_publisher",
    "read_plant_state",
    "start_truth_from_args",
    "truth_key",
]

TRUTH_TOPIC = "sim/truth"


class TruthConfigError(ValueError):
    """Invalid truth-feed option (names the field, the value and what was expected)."""


def truth_key(vehicle: str) -> str:
    """``flightstack/<vehicle>/sim/truth`` (the vehicle name is validated like every bus vehicle name)."""
    get_name({"vehicle": vehicle}, "vehicle")
    return f"flightstack/{vehicle}/{TRUTH_TOPIC}"


def _vehicle_of_key(key: str) -> str | None:
    """The vehicle of ``flightstack/<vehicle>/sim/truth`` or of a bus key ``flightstack/<vehicle>/<topic>``."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == "flightstack" and "/".join(parts[2:]) == TRUTH_TOPIC:
        return parts[1]
    return vehicle_from_key(key)


class TruthPublisher:
    """Publishes the plant's true state on ``flightstack/<vehicle>/sim/truth`` (application/json)."""

    def __init__(self, session: Any, vehicle: str) -> None:
        self.vehicle = vehicle
        self.key = truth_key(vehicle)
        self.seq = 0
        self._pub = session.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_JSON)

    def publish(self, pos_enu_m: Any, vel_enu_mps: Any, quat_wxyz: Any, stamp_s: float, *,
                omega_flu_radps: Any = None) -> int:
        """Publish one true state; returns its sequence number.

        Raises:
            ValueError: non-finite values or wrong shapes (``encode_state`` refuses NaN; shapes checked here).
        """
        pos = _vec("pos_enu_m", pos_enu_m, 3)
        vel = _vec("vel_enu_mps", vel_enu_mps, 3)
        q = _vec("quat_wxyz", quat_wxyz, 4)
        om = None if omega_flu_radps is None else _vec("omega_flu_radps", omega_flu_radps, 3)
        msg = StateMessage(self.vehicle, float(stamp_s), self.seq, pos, vel, q, om)
        self._pub.put(encode_state(msg))
        seq = self.seq
        self.seq += 1
        return seq

    def publish_plant_state(self, state: Any, stamp_s: float | None = None) -> int:
        """Publish a ``sim.plant.PlantState`` (stamp default ``time.time()``)."""
        return self.publish(state.pos_enu_m, state.vel_enu_mps, state.quat_wxyz,
                            time.time() if stamp_s is None else stamp_s, omega_flu_radps=state.omega_flu_radps)

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> TruthPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _vec(name: str, value: Any, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: got shape {a.shape}, expected ({n},)")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: got {a.tolist()}, expected finite numbers")
    return a


class TruthSubscriber:
    """Keeps the latest validated true state of one vehicle (Zenoh callback thread; thread-safe reads).

    Args:
        session: an open Zenoh session.
        vehicle: the vehicle whose truth to follow.
        key: key to subscribe to (default ``truth_key(vehicle)``; e.g. ``flightstack/<vehicle>/state`` to
            follow the vehicle's own published estimate, same schema).
        limits, clock, check_stamps: as for :class:`flightstack.bus.ObstacleMap` (stamps vs ``clock()``).
        on_message: optional callback after each accepted message (runs on the Zenoh thread).

    Rejected messages (bad schema/values, wrong vehicle, stamps out of order) never replace the latest
    good one; they are counted per reason in ``stats`` and logged (throttled).
    """

    def __init__(self, session: Any, vehicle: str, *, key: str | None = None, limits: BusLimits | None = None,
                 clock: Callable[[], float] = time.time, check_stamps: bool = True,
                 on_message: Callable[[StateMessage], None] | None = None) -> None:
        self.vehicle = vehicle
        self.key = truth_key(vehicle) if key is None else str(key)
        self.limits = limits or BusLimits()
        self._clock = clock
        self._check_stamps = check_stamps
        self._on_message = on_message
        self._cond = threading.Condition()
        self._latest: StateMessage | None = None
        self._received_mono: float | None = None
        self.stats = MessageStats(f"TruthSubscriber[{vehicle}]")
        self._sub = session.declare_subscriber(self.key, self._callback)

    def _callback(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            self.ingest(sample.payload.to_bytes(), key=key, encoding=sample_encoding(sample))
        except Exception:  # never let an exception escape into the Zenoh runtime
            log.exception("TruthSubscriber: unexpected error handling a sample on %r", key)

    def ingest(self, payload: bytes | str, *, key: str = "", encoding: str | None = None) -> StateMessage | None:
        """Validate and store one message; returns it, or None if rejected. Never raises BusMessageError."""
        try:
            kv = _vehicle_of_key(key) if key else self.vehicle
            if kv != self.vehicle:
                raise BusMessageError("vehicle", "key", key, f"a key of vehicle {self.vehicle!r}")
            check_encoding(encoding)
            now = self._clock() if self._check_stamps else None
            msg = decode_state(payload, limits=self.limits, now_s=now, vehicle=self.vehicle)
            with self._cond:
                last = self._latest
                if last is not None and msg.stamp_s < last.stamp_s:
                    raise BusMessageError("out_of_order", "stamp_s", msg.stamp_s,
                                          f">= the last accepted stamp {last.stamp_s}")
                self._latest = msg
                self._received_mono = time.monotonic()
                self._cond.notify_all()
        except BusMessageError as err:
            self.stats.rejected(err, key)
            return None
        self.stats.accepted()
        if self._on_message is not None:
            self._on_message(msg)
        return msg

    @property
    def latest(self) -> StateMessage | None:
        """The latest accepted message (None before the first)."""
        with self._cond:
            return self._latest

    def latest_with_age(self) -> tuple[StateMessage | None, float]:
        """(latest message, seconds (monotonic) since it arrived; inf if none), read atomically."""
        with self._cond:
            if self._latest is None or self._received_mono is None:
                return None, float("inf")
            return self._latest, time.monotonic() - self._received_mono

    def age_s(self) -> float:
        """Seconds (monotonic) since the latest accepted message arrived; inf if none."""
        return self.latest_with_age()[1]

    def wait(self, timeout_s: float, *, newer_than_seq: int | None = None) -> StateMessage | None:
        """Block up to ``timeout_s`` for a message (with ``seq > newer_than_seq`` if given); None on timeout."""
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        with self._cond:
            while True:
                m = self._latest
                if m is not None and (newer_than_seq is None or m.seq > newer_than_seq):
                    return m
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def counts(self) -> dict[str, object]:
        return self.stats.counts()

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> TruthSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_plant_state(plant: Any, *, tries: int = 5) -> Any:
    """``plant.state`` read from another thread than the one stepping the plant: two identical consecutive
    reads (time, position, quaternion) are one plant step's state; after ``tries`` disagreements the last
    read is returned (at most one plant step mixed)."""
    st = plant.state
    for _ in range(max(1, tries)):
        st2 = plant.state
        if (st2.t_s == st.t_s and np.array_equal(st2.pos_enu_m, st.pos_enu_m)
                and np.array_equal(st2.quat_wxyz, st.quat_wxyz) and np.array_equal(st2.vel_enu_mps, st.vel_enu_mps)):
            return st2
        st = st2
    return st


@dataclass
class TruthFeed:
    """A running truth publisher thread (from :func:`attach_truth_publisher`); ``close()`` stops it."""

    publisher: TruthPublisher
    rate_hz: float
    thread: threading.Thread
    stop_event: threading.Event
    n_published: int = 0
    n_errors: int = 0
    owns_session: Any = None

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread, undeclare the publisher (and close the session if this feed opened it)."""
        self.stop_event.set()
        if self.thread.is_alive() and self.thread is not threading.current_thread():
            self.thread.join(timeout_s)
        try:
            self.publisher.close()
        except Exception:  # the session may already be closed
            log.debug("TruthFeed: publisher already closed", exc_info=True)
        if self.owns_session is not None:
            self.owns_session.close()
            self.owns_session = None

    def __enter__(self) -> TruthFeed:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def attach_truth_publisher(autopilot: Any, session: Any, vehicle: str, rate_hz: float = 50.0, *,
                           stop_event: threading.Event | None = None) -> TruthFeed:
    """Publish ``autopilot.plant.state`` at ``rate_hz`` from a daemon thread until ``feed.close()``.

    ``autopilot`` is anything with a ``plant`` attribute (e.g. ``sim.autopilot.MockAutopilot``) or a plant
    itself (has ``state``). Stamps are ``time.time()`` at the read. Errors while reading/publishing are
    counted (``n_errors``) and logged, never raised into the autopilot.

    Raises:
        TruthConfigError: ``rate_hz`` not in (0, 1000], or an object without ``plant``/``state``.
    """
    rate = float(rate_hz)
    if not (0.0 < rate <= 1000.0):
        raise TruthConfigError(f"rate_hz: got {rate_hz!r}, expected 0 < rate_hz <= 1000")
    if hasattr(autopilot, "plant"):
        def get_plant() -> Any:
            return autopilot.plant
    elif hasattr(autopilot, "state"):
        def get_plant() -> Any:
            return autopilot
    else:
        raise TruthConfigError(f"autopilot: got {type(autopilot).__name__}, expected an object with a 'plant' "
                               "(MockAutopilot) or a 'state' (Plant)")
    pub = TruthPublisher(session, vehicle)
    stop = stop_event or threading.Event()
    feed = TruthFeed(pub, rate, threading.Thread(), stop)

    def loop() -> None:
        period = 1.0 / rate
        next_t = time.monotonic()
        last_err_log = -1e18
        while not stop.is_set():
            try:
                st = read_plant_state(get_plant())
                pub.publish_plant_state(st, time.time())
                feed.n_published += 1
            except Exception as exc:  # a bad read or a closed session must not kill the autopilot
                feed.n_errors += 1
                if time.monotonic() - last_err_log > 5.0:
                    last_err_log = time.monotonic()
                    log.warning("truth feed: cannot publish the plant state (#%d): %s", feed.n_errors, exc)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (e.g. paused): do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            if delay > 0:
                stop.wait(delay)

    feed.thread = threading.Thread(target=loop, name=f"truth-feed-{vehicle}", daemon=True)
    feed.thread.start()
    log.info("truth feed: publishing %s at %.0f Hz", pub.key, rate)
    return feed


# ------------------------------------------------------------------------------------------ CLI helpers
def add_truth_arguments(parser: argparse.ArgumentParser) -> None:
    """``--zenoh-connect/--zenoh-listen EP`` (repeatable), ``--vehicle``, ``--truth-rate`` for a process that
    publishes the truth feed (e.g. ``flightstack sim-autopilot``). No endpoint given: no feed."""
    g = parser.add_argument_group("ground-truth feed (Zenoh, flightstack/<vehicle>/sim/truth)")
    g.add_argument("--zenoh-connect", action="append", default=None, metavar="EP",
                   help="publish the true state over Zenoh, connecting to EP (e.g. tcp/127.0.0.1:7447; repeatable)")
    g.add_argument("--zenoh-listen", action="append", default=None, metavar="EP",
                   help="publish the true state over Zenoh, listening on EP (repeatable)")
    g.add_argument("--vehicle", default="uav1", help="vehicle name in the truth key (default uav1)")
    g.add_argument("--truth-rate", type=float, default=50.0, help="truth publishing rate, Hz (default 50)")


def start_truth_from_args(autopilot: Any, args: argparse.Namespace) -> TruthFeed | None:
    """Open a loopback Zenoh session from ``args`` and attach the feed; None if no endpoint was given.

    Raises:
        flightstack.bus.BusConfigError: a bad / non-loopback endpoint.
        TruthConfigError: a bad rate.
    """
    connect = list(getattr(args, "zenoh_connect", None) or [])
    listen = list(getattr(args, "zenoh_listen", None) or [])
    if not connect and not listen:
        return None
    from flightstack.bus.session import open_session, zenoh_config

    cfg = zenoh_config("peer", listen=listen, connect=connect)  # validates the endpoints before opening
    rate = float(getattr(args, "truth_rate", 50.0))
    if not (0.0 < rate <= 1000.0):
        raise TruthConfigError(f"--truth-rate: got {rate!r}, expected 0 < rate <= 1000 Hz")
    vehicle = str(getattr(args, "vehicle", "uav1"))
    try:
        truth_key(vehicle)
    except BusMessageError as exc:
        raise TruthConfigError(f"--vehicle: {exc}") from None
    session = open_session(cfg)
    try:
        feed = attach_truth_publisher(autopilot, session, vehicle, rate)
    except Exception:
        session.close()
        raise
    feed.owns_session = session
    return feed

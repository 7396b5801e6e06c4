"""The Zenoh session a SITL run holds and others join (a router on ``tcp/127.0.0.1:PORT``), counting what
crosses the bus."""

from __future__ import annotations

import contextlib
import threading
from typing import Any


class BusHub:
    """The Zenoh session that others join: a router listening on ``endpoint`` (``tcp/127.0.0.1:PORT``).

    Every SITL process connects to it; an outside tool connects to it in client mode (a Zenoh router
    forwards between its peers and its clients; with gossip scouting off, not between two peers, which is
    why the SITL processes that exchange data also link to each other directly). Meanwhile it counts what
    crosses the bus: obstacle snapshots (from perception), the plant's truth feed (from the autopilot), the
    onboard's state / plan / status and the onboard phases in order; :meth:`status_changes` and
    :meth:`latest_state` give a vehicle's onboard phase changes and last state (the harness's phase lines).
    """

    def __init__(self, endpoint: str, vehicle: str) -> None:
        from flightstack.bus import FleetView, ObstacleMap, ObstacleSubscriber, open_session, zenoh_config
        from sim.truth import TruthSubscriber

        try:
            self.session = open_session(zenoh_config("router", listen=[endpoint]))
        except Exception as exc:  # zenoh raises its own error type (e.g. address already in use)
            raise ValueError(f"--zenoh-port: cannot listen on {endpoint} ({exc}); is another session using it? "
                             "expected a free port (e.g. --zenoh-port 0 picks one)") from None
        self.endpoint = endpoint
        self.vehicle = vehicle
        self._lock = threading.Lock()
        self._seen: dict[str, Any] = {"snapshots": 0, "truth": 0, "state": 0, "plan": 0, "status": 0,
                                      "phases": [], "obstacle_ids": [], "max_obstacles": 0}
        self._ids: set[str] = set()
        self._changes: dict[str, list[Any]] = {}  # vehicle -> its status messages where mode/failsafe/armed changed
        self.fleet = FleetView(self.session, on_message=self._on_fleet)
        self.truth = TruthSubscriber(self.session, vehicle, on_message=lambda _m: self._count("truth"))
        self.map = ObstacleMap(vehicle)
        self.obstacles = ObstacleSubscriber(self.session, vehicle, self.map, on_update=self._on_snapshot)

    def _count(self, key: str) -> None:
        with self._lock:
            self._seen[key] += 1

    def _on_fleet(self, topic: str, msg: Any) -> None:
        with self._lock:
            self._seen[topic] += 1
            if topic == "status" and (not self._seen["phases"] or self._seen["phases"][-1] != msg.mode):
                self._seen["phases"].append(msg.mode)
            if topic == "status":
                changes = self._changes.setdefault(msg.vehicle, [])
                if not changes or (changes[-1].mode, changes[-1].failsafe, changes[-1].armed) != (
                        msg.mode, msg.failsafe, msg.armed):
                    changes.append(msg)

    def _on_snapshot(self, snap: Any) -> None:
        with self._lock:
            self._seen["snapshots"] += 1
            self._ids.update(o.id for o in snap.obstacles)
            self._seen["max_obstacles"] = max(self._seen["max_obstacles"], len(snap.obstacles))

    def counts(self) -> dict[str, Any]:
        with self._lock:
            out = dict(self._seen)
            out["phases"] = list(self._seen["phases"])
            out["obstacle_ids"] = sorted(self._ids)
        return out

    def status_changes(self, vehicle: str | None = None, start: int = 0) -> list[Any]:
        """``vehicle``'s (default the hub's) onboard status messages (``flightstack.bus.StatusMessage``) where its
        phase, fault or armed flag changed, in order, from index ``start`` on."""
        with self._lock:
            return list(self._changes.get(vehicle or self.vehicle, [])[start:])

    def latest_state(self, vehicle: str | None = None) -> Any:
        """The last onboard state (``flightstack.bus.StateMessage``) of ``vehicle`` (default the hub's), or None."""
        return self.fleet.states().get(vehicle or self.vehicle)

    def close(self) -> None:
        for part in (self.obstacles, self.truth, self.fleet):
            with contextlib.suppress(Exception):
                part.close()
        self.session.close()

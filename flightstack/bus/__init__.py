"""Obstacle / state / plan / status messages over Zenoh: schema, validation, sessions, pub/sub."""

from flightstack.bus.fleet import FleetView, PlanPublisher, StatePublisher, StatusPublisher
from flightstack.bus.obstacles import ObstacleMap, ObstaclePublisher, ObstacleSubscriber, PredictedObstacles
from flightstack.bus.schema import (
    ObstacleSnapshot,
    PlanMessage,
    StateMessage,
    StatusMessage,
    TrackedObstacle,
    decode_obstacles,
    decode_plan,
    decode_state,
    decode_status,
    encode_obstacles,
    encode_plan,
    encode_state,
    encode_status,
    key_for,
)
from flightstack.bus.session import BusConfigError, check_endpoint, open_session, zenoh_config
from flightstack.bus.validate import REJECT_REASONS, BusLimits, BusMessageError

__all__ = [
    "REJECT_REASONS", "BusConfigError", "BusLimits", "BusMessageError", "FleetView", "ObstacleMap",
    "ObstaclePublisher", "ObstacleSnapshot", "ObstacleSubscriber", "PlanMessage", "PlanPublisher",
    "PredictedObstacles", "StateMessage", "StatePublisher", "StatusMessage", "StatusPublisher",
    "TrackedObstacle", "check_endpoint", "decode_obstacles", "decode_plan", "decode_state", "decode_status",
    "encode_obstacles", "encode_plan", "encode_state", "encode_status", "key_for", "open_session",
    "zenoh_config",
]

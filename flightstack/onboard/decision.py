"""What the mission state machine reads and returns: :class:`Observation` in, :class:`Decision` out, with its
phases, fault reasons and the onboard process's exit codes (:mod:`flightstack.onboard.state_machine`)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from flightstack.types import TrajectorySetpoint


class Phase(str, enum.Enum):
    WAIT_LINK = "WAIT_LINK"
    WAIT_STATE = "WAIT_STATE"
    STREAM_SETPOINTS = "STREAM_SETPOINTS"
    ARM = "ARM"
    TAKEOFF = "TAKEOFF"
    TRACK = "TRACK"
    LAND = "LAND"
    DONE = "DONE"
    FAILSAFE = "FAILSAFE"


class Fault(str, enum.Enum):
    NONE = "none"
    LINK_LOST = "link_lost"
    TELEMETRY_TIMEOUT = "telemetry_timeout"
    PLANNER = "planner"  # consecutive fallback/unsafe plans
    STALE_OBSTACLES = "stale_obstacles"
    PILOT_OVERRIDE = "pilot_override"
    STOP_REQUESTED = "stop_requested"
    RESTART_IN_AIR = "restart_in_air"
    TAKEOFF_TIMEOUT = "takeoff_timeout"


TRANSIENT = (Fault.LINK_LOST, Fault.TELEMETRY_TIMEOUT, Fault.PLANNER, Fault.STALE_OBSTACLES)
# final COMMAND_ACK results that refuse a takeoff (a missing ack is left to takeoff_timeout_s)
TAKEOFF_REFUSALS = ("TEMPORARILY_REJECTED", "DENIED", "UNSUPPORTED", "FAILED", "CANCELLED")

# Exit codes of the onboard process.
EXIT_OK = 0  # mission flown (or stopped cleanly)
EXIT_MISSION_FAILED = 1  # could not arm/take off/land in time, mission time limit
EXIT_HANDED_BACK = 3  # the pilot took over; we stopped commanding


@dataclass(frozen=True)
class Observation:
    """What the loop knows at one tick (monotonic time ``now_s``)."""

    now_s: float
    link_ok: bool = False  # heartbeats arriving
    telemetry_ok: bool = False  # position fresh
    armed: bool = False
    in_air: bool = False
    offboard: bool = False  # OFFBOARD (PX4) / GUIDED (ArduPilot)
    autopilot_hold: bool = False  # the autopilot's own hold/loiter mode
    landing: bool = False  # LAND/RTL mode
    mode: str = ""  # mode name, for reports
    landed_known: bool = True  # the autopilot reported its landed state (or long enough without one)
    # the autopilot's own verdict: EXTENDED_SYS_STATE landed_state == IN_AIR (True/False); None = it sends none
    # (then ``in_air``, the estimate-based rule, decides); a takeoff completes only with it (and near the target)
    autopilot_in_air: bool | None = None
    pos_enu_m: tuple[float, float, float] | None = None
    speed_mps: float | None = None  # horizontal+vertical speed from telemetry (None: unknown)
    yaw_rad: float = 0.0
    # without fresh telemetry, the plan in force propagated to now (:func:`~flightstack.onboard.braking.
    # propagated_state`): where the autopilot is told to be, its position and speed (None: telemetry fresh, or no
    # plan streamed)
    plan_pos_enu_m: tuple[float, float, float] | None = None
    plan_speed_mps: float | None = None
    obstacles_ok: bool = True
    plan_ok: bool | None = None  # None: no new plan this tick
    goal_reached: bool = False
    mission_over: bool = False  # mission time limit exceeded
    stop_requests: int = 0  # SIGTERM/SIGINT count
    takeoff_result: str = ""  # the autopilot's answer to the last takeoff command ("" = none; MAV_RESULT name)
    # the autopilot needs setpoints streaming before it accepts OFFBOARD (PX4: yes; ArduCopter's GUIDED: no)
    needs_prestream: bool = True


@dataclass
class Decision:
    """What the loop must do this tick."""

    phase: Phase
    fault: Fault = Fault.NONE
    stream: str = "none"  # "none" | "hold" | "plan"
    setpoint: TrajectorySetpoint | None = None  # for stream == "hold"
    run_planner: bool = False
    # for run_planner: plan towards holding here (position, yaw; zero velocity) instead of the mission's reference
    hold_reference: TrajectorySetpoint | None = None
    freeze_obstacles: bool = False  # for run_planner: plan among the obstacles of the last applied plan (stale data)
    propagate_state: bool = False  # for run_planner: plan from the plan in force propagated to now (stale telemetry)
    clock_running: bool = False
    mission_start: str | None = None  # "zero" | "nearest": (re)start the mission clock
    commands: list[tuple] = field(default_factory=list)  # ("set_mode", "offboard"|"hold"|"land"), ("arm",),
    #                                                    ("takeoff", alt_m), ("land",)
    events: list[str] = field(default_factory=list)
    exit_code: int | None = None  # set: the process should exit now

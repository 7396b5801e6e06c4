"""Onboard configuration: one TOML file, validated field by field.

Every section and key is a frozen dataclass field below with its doc line, unit and range
(:func:`flightstack.params.param`); ``deploy/jetson/flightstack.toml`` is generated from them
(:mod:`flightstack.onboard.config_file`) and holds :func:`deployed_config`. Validation errors raise
:class:`ConfigError` naming the key (``link.url``), the value and what was expected.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flightstack.params import ParamError, build_section, param, toml_value

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - JetPack 6 ships Python 3.10
    import tomli as tomllib


class ConfigError(ParamError):
    """Invalid onboard configuration; the message names the key, the value and what was expected."""


def _f(default: Any, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
       choices: tuple[Any, ...] | None = None, doc: str = "", unit: str = "") -> Any:
    """A dataclass field with validation metadata (:func:`flightstack.params.param`)."""
    return param(default, lo=lo, hi=hi, lo_open=lo_open, choices=choices, doc=doc, unit=unit)


@dataclass(frozen=True)
class VehicleConfig:
    name: str = _f("uav0", doc="vehicle name; Zenoh keys are flightstack/<name>/obstacles, .../state, .../plan, "
                   ".../status")


@dataclass(frozen=True)
class LinkConfig:
    url: str = _f("udpin://127.0.0.1:14540", doc="MAVLink connection: udpin://HOST:PORT (listen; with mavlink-router "
                  "its UDP client endpoint), udpout://HOST:PORT (send first) or serial:///dev/ttyTHS1:921600 (the "
                  "Jetson's UART to the autopilot); hosts are IPv4 literals, broadcast/multicast are refused")
    allow_non_loopback: bool = _f(False, doc="accept UDP hosts outside 127.0.0.0/8 (an autopilot on the vehicle's "
                                  "Ethernet); loopback only by default")
    autopilot: str = _f("px4", choices=("px4", "ardupilot"),
                        doc="autopilot personality: px4 (OFFBOARD) or ardupilot (copter, GUIDED)")
    target_system: int = _f(1, lo=1, hi=255, doc="MAVLink system id of the autopilot we command")
    target_component: int = _f(1, lo=0, hi=255, doc="MAVLink component id of the autopilot we command")
    source_system: int = _f(1, lo=1, hi=255, doc="our own MAVLink system id (the vehicle's)")
    source_component: int = _f(191, lo=1, hi=255, doc="our own MAVLink component id (191 = "
                               "MAV_COMP_ID_ONBOARD_COMPUTER)")
    heartbeat_hz: float = _f(1.0, lo=0.0, lo_open=True, hi=50.0, unit="Hz",
                             doc="rate of our own HEARTBEAT (the autopilot watches it)")
    connect_timeout_s: float = _f(10.0, lo=0.0, lo_open=True, unit="s",
                                  doc="WAIT_LINK reports 'no heartbeat' after this long (it keeps waiting)")
    link_timeout_s: float = _f(3.0, lo=0.0, lo_open=True, unit="s",
                               doc="no autopilot HEARTBEAT for this long = link lost (FAILSAFE link_lost); PX4 beats "
                               "at 1 Hz with gaps up to 2.3 s under load, QGroundControl and MAVSDK also use 3 s")
    telemetry_timeout_s: float = _f(0.5, lo=0.0, lo_open=True, unit="s",
                                    doc="no position telemetry for this long = telemetry lost (FAILSAFE "
                                    "telemetry_timeout); must exceed one loop period")
    command_retry_s: float = _f(1.0, lo=0.0, lo_open=True, unit="s",
                                doc="resend an arm/mode/land command that has not taken effect after this long")


@dataclass(frozen=True)
class MissionConfig:
    file: str = _f("mission.json", doc="mission JSON (reference trajectory, goal, static obstacles; `flightstack sitl` "
                   "writes one per scenario); relative to this file")
    start: str = _f("pilot", choices=("pilot", "auto"),
                    doc="pilot: stream setpoints and wait for the pilot to select OFFBOARD and arm (the safe choice "
                    "on a real vehicle); auto: select OFFBOARD and arm by ourselves (simulation, test stands)")
    takeoff_alt_m: float = _f(1.0, lo=0.2, hi=100.0, unit="m", doc="takeoff: climb this far above the start position")
    takeoff_climb_mps: float = _f(0.8, lo=0.0, lo_open=True, hi=5.0, unit="m/s", doc="takeoff climb rate")
    goal_tolerance_m: float = _f(0.5, lo=0.0, lo_open=True, unit="m", doc="the goal counts as reached within this")
    at_goal: str = _f("land", choices=("land", "hold"),
                      doc="at the goal: land (hold land_hold_s, then land) or hold (until stopped)")
    land_hold_s: float = _f(1.0, lo=0.0, unit="s", doc="hold this long before landing")
    arm_timeout_s: float = _f(10.0, lo=0.0, lo_open=True, unit="s", doc="give up (exit 1) when arming takes longer")
    takeoff_timeout_s: float = _f(20.0, lo=0.0, lo_open=True, unit="s",
                                  doc="the takeoff not complete after this long: FAILSAFE takeoff_timeout")
    land_timeout_s: float = _f(30.0, lo=0.0, lo_open=True, unit="s",
                               doc="give up (exit 1; the autopilot keeps landing) when landing takes longer")
    land_check_clear: bool = _f(True, doc="before LAND, check the descent below for obstacles; move to a clear spot")
    land_clearance_m: float = _f(0.3, lo=0.0, hi=5.0, unit="m",
                                 doc="room around the body kept by the descent and the move")
    land_search_radius_m: float = _f(5.0, lo=0.0, lo_open=True, hi=50.0, unit="m",
                                     doc="farthest landing spot considered")
    land_relocate_tolerance_m: float = _f(0.3, lo=0.0, lo_open=True, unit="m", doc="at the landing spot within this")
    land_relocate_timeout_s: float = _f(20.0, lo=0.0, lo_open=True, unit="s",
                                        doc="land anyway (reported) when the spot is not reached in this time")
    time_limit_s: float = _f(0.0, lo=0.0, unit="s", doc="mission time limit (tracking time; plus the reference "
                             "time the planner's pace lost); 0 = the mission file's")


@dataclass(frozen=True)
class PlannerConfig:
    name: str = _f("scale_admm", doc="planner from flightstack.planners.registry: scale_admm (alias proposed), obca, "
                   "rda")
    options: dict = _f({}, doc="keyword arguments for flightstack.planners.registry.make_planner, e.g. "
                       "{ device = \"cuda\", budget_s = 0.06 }")
    min_plan_alpha: float = _f(1.0, lo=0.0, doc="a plan whose smallest scale alpha* along the horizon is below this "
                               "is unsafe (not sent)")
    max_fallback_plans: int = _f(10, lo=1, doc="this many consecutive fallback or unsafe plans -> FAILSAFE planner "
                                 "(hold); fallback plans (previous plan shifted, braking) are sent until then")


@dataclass(frozen=True)
class TimingConfig:
    loop_hz: float = _f(10.0, lo=0.0, lo_open=True, hi=100.0, unit="Hz",
                        doc="MPC loop rate; one period is the deadline of each solve (misses are counted)")
    setpoint_hz: float = _f(20.0, lo=20.0, hi=250.0, unit="Hz", doc="setpoint streamer rate (>= 2 x loop_hz); it "
                            "sends the latest plan interpolated in time")
    preoffboard_s: float = _f(1.0, lo=0.0, hi=10.0, unit="s",
                              doc="stream setpoints this long before asking for OFFBOARD (PX4 refuses it without a "
                              "stream; ardupilot: GUIDED is asked for at once)")


@dataclass(frozen=True)
class ObstaclesConfig:
    source: str = _f("mission", choices=("mission", "zenoh"), doc="mission: the mission file's static obstacles; "
                     "zenoh: snapshots on flightstack/<name>/obstacles")
    connect: list = _f(["tcp/127.0.0.1:7447"], doc="Zenoh endpoints to connect to (multicast and gossip scouting are "
                       "always off)")
    listen: list = _f([], doc="Zenoh endpoints to listen on")
    timeout_s: float = _f(1.0, lo=0.0, lo_open=True, unit="s",
                          doc="obstacle data older than this is stale (FAILSAFE stale_obstacles)")
    publish: bool = _f(False, doc="publish our state (10 Hz), each plan sent and the status (on change and 1 Hz) on "
                       "flightstack/<name>/state, .../plan, .../status (ground station, fleet view)")


@dataclass(frozen=True)
class FleetConfig:
    enabled: bool = _f(False, doc="fleet: publish our state and plan and watch the other vehicles' (flightstack/*/plan,"
                       " state) on the [obstacles] Zenoh session")
    avoid_vehicles: bool = _f(True, doc="plan around every other vehicle as a box moving along its published plan")
    # the box is the other vehicle's body (reach 0.26 m at any yaw; 0.04 m thick, 0.2 m covers its tilt); the
    # separation is a margin around it, not a larger box: a box of body + separation is the obstacle itself, and
    # in 2 of 10 hog crossings (11e43c1, 0.5 m box) both vehicles ended inside each other's and deadlocked
    vehicle_half_width_m: float = _f(0.26, lo=0.0, lo_open=True, hi=10.0, unit="m",
                                     doc="half size (east, north) of the box around another vehicle's centre: its body")
    vehicle_half_height_m: float = _f(0.2, lo=0.0, lo_open=True, hi=10.0, unit="m",
                                      doc="half height of the box around another vehicle's centre: its body, tilted")
    vehicle_margin_m: float = _f(0.25, lo=0.0, hi=10.0, unit="m",
                                 doc="keep-out around another vehicle's box on top of the planner's clearance (the "
                                 "fleet's 0.2 m between bodies + 0.05 m for its tracking error); a vehicle already "
                                 "inside it is checked against the box itself, so it can leave")
    max_plan_age_s: float = _f(0.5, lo=0.0, lo_open=True, unit="s",
                               doc="another vehicle's plan (or state) received longer ago than this is dropped")


@dataclass(frozen=True)
class FailsafeConfig:
    action: str = _f("hold", choices=("hold", "land"),
                     doc="what FAILSAFE does in the air for transient faults: hold (position hold) or land")
    recover: bool = _f(True, doc="return to TRACK once a transient fault has been clear for recover_after_s")
    recover_after_s: float = _f(1.0, lo=0.0, unit="s", doc="a fault clear this long counts as over")
    hold_timeout_s: float = _f(30.0, lo=0.0, lo_open=True, unit="s", doc="land after holding this long in FAILSAFE")
    on_link_return: str = _f("resume", choices=("resume", "hold"),
                             doc="link back and the autopilot holding: resume (re-enter OFFBOARD) or hold (leave the "
                             "vehicle to the autopilot); any other mode is the pilot's, never taken back")
    on_restart_in_air: str = _f("hold", choices=("resume", "hold"),
                                doc="process started while the vehicle flies (never re-arms or takes off): resume "
                                "tracking (from OFFBOARD or the autopilot's hold) or hold")
    on_sigterm: str = _f("land", choices=("land", "handback"),
                         doc="SIGTERM in the air: hold sigterm_hold_s, then land or hand back (autopilot hold mode)")
    sigterm_hold_s: float = _f(1.0, lo=0.0, unit="s", doc="hold this long after a stop request")
    brake_on_stop: bool = _f(True, doc="a stop request at speed brakes on the planner (around obstacles), then holds "
                                       "where it stopped; a bare hold overshoots (SITL: 1.3 m from 2.9 m/s)")
    brake_on_stale_obstacles: bool = _f(False, doc="stale obstacle data at speed: the same braking, among the obstacles"
                                                   " of the last plan (opt-in: see the README's known limitations)")
    brake_on_planner: bool = _f(True, doc="the planner failsafe (max_fallback_plans bad plans) at speed: the same "
                                "braking, then the hold; a bare hold overshot ~1 m into the wall from 2.7 m/s (PX4)")
    brake_on_land: bool = _f(True, doc="a landing started from tracking at speed (the mission time limit, the goal): "
                             "the same braking, then the landing's hold and descent where the vehicle stopped")
    brake_on_telemetry_timeout: bool = _f(True, doc="position telemetry timed out at speed: the same braking from "
                                          "the last state propagated along the plan in force (what the autopilot "
                                          "tracks), then a hold where that says it stopped (not at the last, stale, "
                                          "position: behind the vehicle)")
    brake_min_speed_mps: float = _f(0.5, lo=0.0, hi=50.0, unit="m/s", doc="brake on the planner from this speed up")
    brake_settle_speed_mps: float = _f(0.2, lo=0.0, lo_open=True, hi=50.0, unit="m/s",
                                       doc="braking ends below this speed: hold where the vehicle is")
    brake_timeout_s: float = _f(4.0, lo=0.0, lo_open=True, hi=60.0, unit="s",
                                doc="braking ends after this long at the latest: hold where the vehicle is")
    link_loss_guard: bool = _f(True, doc="cut the setpoints' velocity/acceleration feed-forward where the autopilot, "
                                         "flying the last setpoint after a link loss, would drift into an obstacle")
    link_loss_drift_vel_s: float = _f(1.0, lo=0.0, hi=10.0, unit="s",
                                      doc="frozen-setpoint drift per m/s of feed-forward (~1/MPC_XY_P, 1/PSC_POSXY_P)")
    link_loss_drift_acc_s2: float = _f(0.5, lo=0.0, hi=10.0, unit="s^2",
                                       doc="frozen-setpoint drift per m/s^2 of feed-forward")
    link_loss_drift_duration_s: float = _f(2.0, lo=0.0, hi=30.0, unit="s",
                                           doc="how long the drift lasts (COM_OF_LOSS_T + braking): moving obstacles")
    link_loss_guard_max_speed_mps: float = _f(1.5, lo=0.0, hi=50.0, unit="m/s",
                                              doc="plan steps faster than this keep their feed-forward (the vehicle "
                                                  "would trail the plan by ~v/K_p without it)")


@dataclass(frozen=True)
class RecordConfig:
    rrd_path: str = _f("", doc="Rerun recording of the flight ('' = off), e.g. /var/lib/flightstack/flight.rrd; "
                       "relative to this file")
    summary_path: str = _f("", doc="JSON summary (outcome, timing, deadline misses, setpoint gaps) written on exit "
                           "('' = off)")


@dataclass(frozen=True)
class SystemdConfig:
    notify: bool = _f(True, doc="sd_notify READY/WATCHDOG/STATUS when started by systemd (NOTIFY_SOCKET set); "
                      "harmless otherwise")


@dataclass(frozen=True)
class OnboardConfig:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    obstacles: ObstaclesConfig = field(default_factory=ObstaclesConfig)
    fleet: FleetConfig = field(default_factory=FleetConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    systemd: SystemdConfig = field(default_factory=SystemdConfig)
    base_dir: str = field(default=".", compare=False, repr=False)  # the config file's folder

    def resolve_path(self, p: str) -> Path:
        """A path from the config, relative to the config file's folder."""
        path = Path(p).expanduser()
        return path if path.is_absolute() else Path(self.base_dir) / path

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("base_dir", None)
        return d


SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(OnboardConfig)
                             if f.name != "base_dir"}  # type: ignore[misc]

# The deployed planner settings (deploy/jetson/flightstack.toml): scale_admm's compute budget per plan is 0.06 s,
# what every SITL flight and committed result flew (its built-in 0.08 s leaves the 0.1 s loop little slack).
DEPLOYED_PLANNER_OPTIONS: dict[str, Any] = {"budget_s": 0.06}


def deployed_config() -> OnboardConfig:
    """The configuration deploy/jetson/flightstack.toml holds: the defaults, with the deployed planner options."""
    return OnboardConfig(planner=PlannerConfig(options=dict(DEPLOYED_PLANNER_OPTIONS)))


def _build_section(name: str, cls: type, table: Any) -> Any:
    return build_section(name, cls, table, ConfigError)


def _validate_cross(cfg: OnboardConfig) -> None:
    from flightstack.link.connection import LinkUrlError, parse_url

    try:
        parse_url(cfg.link.url, allow_non_loopback=cfg.link.allow_non_loopback)
    except LinkUrlError as exc:
        raise ConfigError(f"link.url: {exc}") from None
    if cfg.timing.setpoint_hz < 2 * cfg.timing.loop_hz:
        raise ConfigError(f"timing.setpoint_hz: {cfg.timing.setpoint_hz} must be at least twice "
                          f"timing.loop_hz ({cfg.timing.loop_hz})")
    if cfg.link.telemetry_timeout_s <= 1.0 / cfg.timing.loop_hz:
        raise ConfigError(f"link.telemetry_timeout_s: {cfg.link.telemetry_timeout_s} must exceed one loop period "
                          f"({1.0 / cfg.timing.loop_hz:.3f} s)")
    if (cfg.obstacles.source == "zenoh" or cfg.obstacles.publish or cfg.fleet.enabled) and not (
            cfg.obstacles.connect or cfg.obstacles.listen):
        raise ConfigError("obstacles.connect: source is 'zenoh' (or publish = true, or fleet.enabled = true) but no "
                          "endpoints are given (connect or listen)")
    for ep in [*cfg.obstacles.connect, *cfg.obstacles.listen]:
        if not ep.startswith(("tcp/", "udp/", "unixsock-stream/")):
            raise ConfigError(f"obstacles endpoints: {ep!r} is not a Zenoh endpoint (expected e.g. tcp/127.0.0.1:7447)")
    fs = cfg.failsafe
    braking_on = (fs.brake_on_stop or fs.brake_on_stale_obstacles or fs.brake_on_planner or fs.brake_on_land
                  or fs.brake_on_telemetry_timeout)
    if braking_on and fs.brake_settle_speed_mps >= fs.brake_min_speed_mps:
        raise ConfigError(f"failsafe.brake_settle_speed_mps: {fs.brake_settle_speed_mps} must be below "
                          f"failsafe.brake_min_speed_mps ({fs.brake_min_speed_mps})")
    if not cfg.vehicle.name or "/" in cfg.vehicle.name or "*" in cfg.vehicle.name:
        raise ConfigError(f"vehicle.name: {cfg.vehicle.name!r}: expected a non-empty name without '/' or '*'")


def config_from_dict(data: dict[str, Any], *, base_dir: str | Path = ".") -> OnboardConfig:
    """Validate a parsed TOML document and build the config (missing keys take their defaults)."""
    if not isinstance(data, dict):
        raise ConfigError(f"config: expected a table, got {type(data).__name__}")
    sections = {}
    for name, table in data.items():
        if name not in SECTIONS:
            raise ConfigError(f"unknown section [{name}] (known sections: {', '.join(SECTIONS)})")
        sections[name] = _build_section(name, SECTIONS[name], table)
    cfg = OnboardConfig(**sections, base_dir=str(base_dir))
    _validate_cross(cfg)
    return cfg


def loads_config(text: str, *, base_dir: str | Path = ".", source: str = "<string>") -> OnboardConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
    return config_from_dict(data, base_dir=base_dir)


def load_config(path: str | Path) -> OnboardConfig:
    """Read and validate a TOML config file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r}: cannot read: {exc.strerror or exc}") from exc
    return loads_config(text, base_dir=path.resolve().parent, source=str(path))


def _toml_value(v: Any) -> str:
    return toml_value(v)


def dumps_config(cfg: OnboardConfig) -> str:
    """Serialise a config to TOML (round-trips through :func:`loads_config`)."""
    lines = []
    for name in SECTIONS:
        section = getattr(cfg, name)
        lines.append(f"[{name}]")
        for f in dataclasses.fields(section):
            lines.append(f"{f.name} = {_toml_value(getattr(section, f.name))}")
        lines.append("")
    return "\n".join(lines)


def field_docs() -> dict[str, str]:
    """``section.key -> doc`` for every documented key (used by the sample config test)."""
    out = {}
    for name, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            out[f"{name}.{f.name}"] = f.metadata.get("doc", "")
    return out

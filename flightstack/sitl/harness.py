"""One SITL flight: every part in its own process, talking over loopback (:func:`run_sitl`).

Processes: the mock PX4 autopilot (``flightstack sim-autopilot``, real MAVLink 2 over UDP, rotorpy plant in
real time, publishing the plant's true state on ``flightstack/<vehicle>/sim/truth``), the simulated perception
(``flightstack perception``: at 10 Hz, the obstacles inside the scenario's 20 x 20 x 6 m sensing box around the
vehicle's TRUE pose, on ``flightstack/<vehicle>/obstacles``) and the onboard process (``flightstack run
--config``, exactly what runs on the Jetson, with the deployed configuration: :mod:`flightstack.sitl.onboard_config`;
its planner gets obstacles only over Zenoh). The vehicle is ``uav1`` unless told otherwise.

Zenoh: this process holds the session that others join (:class:`~flightstack.sitl.hub.BusHub`), a router
listening on ``tcp/127.0.0.1:7447`` (``zenoh_port``; 0 picks a free port). Every child connects to it, so an
outside tool connecting there in client mode sees and can publish everything. With gossip scouting off a router
does not forward between two peers, so the children that exchange data also link directly: perception listens
on a second free loopback port that the autopilot (truth -> perception) and the onboard (obstacles -> onboard)
connect to.

This process only orchestrates them (and, with link faults, relays the MAVLink traffic:
:mod:`flightstack.sitl.relay`; the faults: :mod:`flightstack.sitl.faults`), says where the flight is as it happens
(:mod:`flightstack.sitl.phases`), counts what crosses the bus, then judges the flight from the autopilot's ground
truth (:func:`flightstack.sitl.result.analyse`, by :mod:`sim.judge`).
"""

from __future__ import annotations

import json
import logging
import signal
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.sitl.faults import LINK_FAULT_MODES, LINK_FAULTS, Fault, FaultSchedule
from flightstack.sitl.hub import BusHub
from flightstack.sitl.onboard_config import sitl_sections, write_checked_onboard_config
from flightstack.sitl.phases import PhaseReporter
from flightstack.sitl.processes import (
    AUTOPILOT_PRIORITY_BOOST,
    PERCEPTION_RATE_HZ,
    PILOT_WAIT_PATTERN,
    TRACK_PATTERN,
    TRUTH_RATE_HZ,
    Child,
    check_zenoh_port,
    child_env,
    free_port,
    stop_children,
)
from flightstack.sitl.relay import MavlinkRelay, send_pilot_arm, send_pilot_mode
from flightstack.sitl.result import SitlResult, analyse

logger = logging.getLogger(__name__)

DEFAULT_VEHICLE = "uav1"
DEFAULT_ZENOH_PORT = 7447


def _read_json(path: Path, what: str, child: Child, problems: list[str]) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        problems.append(f"{what} missing ({exc}); {child.name} log tail:\n{child.tail()}")
        return {}


def read_autopilot_record(ap_dir: Path, child: Child, problems: list[str]) -> tuple[dict[str, Any],
                                                                                   dict[str, np.ndarray]]:
    """The mock autopilot's summary and ground-truth trajectory in ``ap_dir`` (empty ones, and a problem, if
    missing)."""
    traj: dict[str, np.ndarray] = {"t": np.zeros(0), "pos_enu": np.zeros((0, 3)), "quat_wxyz": np.zeros((0, 4))}
    try:
        summary = json.loads((ap_dir / "autopilot.json").read_text())
        with np.load(ap_dir / "trajectory.npz") as z:
            traj = {k: z[k] for k in z.files}
    except (OSError, json.JSONDecodeError, ValueError) as exc:
        problems.append(f"autopilot record missing ({exc}); autopilot log tail:\n{child.tail()}")
        return {}, traj
    return summary, traj


class _Flight:
    """The running processes of one flight and the faults that act on them."""

    def __init__(self, work: Path, env: dict[str, str], onboard_cmd: list[str], nice: int, personality: str,
                 ap_port: int, relay: MavlinkRelay | None) -> None:
        self.work, self.env, self.onboard_cmd, self.nice = work, env, onboard_cmd, nice
        self.personality, self.ap_port, self.relay = personality, ap_port, relay
        self.children: list[Child] = []
        self.fault_log: list[dict[str, Any]] = []
        self.n_restarts = 0
        self.restore: list[tuple[float, str, str]] = []  # (time, relay direction, mode)
        self.resume_obstacles_at: float | None = None
        self.hogs: list[Any] = []  # sim.cpu_hog.CpuHog of the cpu-hog faults (stopped by end_hogs)
        self.perception: Child | None = None
        self.autopilot: Child | None = None
        self.onboard: Child | None = None

    def start(self, name: str, cmd: list[str], log: str, nice_boost: int = 0, **kw: Any) -> Child:
        c = Child(name, cmd, self.env, self.work / log, nice=self.nice - nice_boost, **kw)
        self.children.append(c)
        return c

    def start_onboard(self) -> None:
        n = self.n_restarts + 1
        suffix = str(n) if n > 1 else ""
        self.onboard = self.start(f"onboard{suffix}", self.onboard_cmd, f"onboard{suffix}.log", watch=TRACK_PATTERN,
                                  watch2=None if n > 1 else PILOT_WAIT_PATTERN)

    def apply(self, f: Fault, t_track: float, now: float, schedule: FaultSchedule) -> bool:
        """Inject ``f``; True when the onboard process was restarted (tracking starts again)."""
        assert self.onboard is not None and self.perception is not None
        self.fault_log.append({"kind": f.kind, "arg": f.arg, "t_after_track_s": t_track})
        logger.warning("fault %s %s at %.2f s after tracking started", f.kind, f.arg, t_track)
        if f.kind == "sigterm":
            self.onboard.terminate()
        elif f.kind == "restart":
            self.onboard.proc.kill()
            self.onboard.wait(5.0)
            self.n_restarts += 1
            self.start_onboard()
            schedule.after_restart()
            return True
        elif f.kind == "pilot-mode":
            send_pilot_mode(self.ap_port, f.arg, self.personality)
        elif f.kind == "cpu-hog":
            from sim.cpu_hog import CpuHog

            hog = CpuHog(f.hog_cores, duration_s=f.hog_duration_s).start()
            self.hogs.append(hog)
            self.fault_log[-1].update(pids=hog.pids, pgid=hog.pgid)
        elif f.kind == "obstacle-loss":
            self.perception.proc.send_signal(signal.SIGSTOP)
            self.resume_obstacles_at = now + f.duration_s
        elif self.relay is not None:
            dirs, mode = LINK_FAULT_MODES[f.kind]
            for d in dirs:
                setattr(self.relay, d, mode)
                self.restore.append((now + f.duration_s, d, "pass"))
        return False

    def restore_due(self, now: float, track_t0: float | None) -> None:
        """End the faults whose duration is over."""
        assert self.perception is not None
        if self.resume_obstacles_at is not None and now >= self.resume_obstacles_at:
            self.perception.proc.send_signal(signal.SIGCONT)
            self.resume_obstacles_at = None
            self.fault_log.append({"kind": "restore", "arg": "perception", "t_after_track_s": now - (track_t0 or now)})
        for item in list(self.restore):
            if now >= item[0]:
                setattr(self.relay, item[1], item[2])
                self.restore.remove(item)
                self.fault_log.append({"kind": "restore", "arg": item[1], "t_after_track_s": now - (track_t0 or now)})
        for hog in self.hogs:
            if hog.stopped_at_s is not None:
                continue
            hog.cpu_time_s()  # sampled while it spins: a spinner that stopped itself reads 0
            if not hog.running:  # its duration is over (the spinners stopped)
                hog.stop()
                self.fault_log.append({"kind": "restore", "arg": "cpu-hog", "t_after_track_s": now - (track_t0 or now),
                                       **hog.record()})

    def end_hogs(self) -> None:
        """Stop every cpu-hog still spinning (the flight is over), logging what each did."""
        for hog in self.hogs:
            if hog.stopped_at_s is None:
                hog.stop()
                self.fault_log.append({"kind": "restore", "arg": "cpu-hog", "t_after_track_s": None, **hog.record()})


def run_sitl(scenario_name: str, seed: int, *, planner: str, planner_options: dict[str, Any],
             overrides: dict[str, Any], faults: list[Fault], work: Path, timeout_s: float | None,
             autopilot_args: list[str], pilot_start: bool = False, nice: int = 0,
             perception_args: list[str] | None = None, vehicle: str = DEFAULT_VEHICLE,
             zenoh_port: int = DEFAULT_ZENOH_PORT, autopilot: str = "px4",
             progress: Callable[[str], None] | None = None) -> SitlResult:
    """Fly one SITL mission in ``work``; returns its :class:`~flightstack.sitl.result.SitlResult`.

    ``planner_options`` update the deployed config's planner options (:func:`sitl_sections`), ``overrides``
    (``{"section.key": value}``) come last. ``zenoh_port``: the hub listens on ``tcp/127.0.0.1:<zenoh_port>``
    (0 = a free port). ``progress(line)`` hears the flight's phases as they happen (default: the log).

    Raises:
        ValueError: bad overrides / onboard config, a port outside 0..65535 or one the hub cannot listen on.
    """
    from flightstack.onboard.mission import mission_from_scenario, save_mission
    from sim.world import make_scenario

    wall0 = time.monotonic()
    scenario = make_scenario(scenario_name, seed)
    work.mkdir(parents=True, exist_ok=True)
    # the mission file keeps the static map: with obstacles.source = "zenoh" the onboard plans only around what
    # arrives over Zenoh and uses the file's map just for the planner warm-up and the recording's world view
    save_mission(mission_from_scenario(scenario), work / "mission.json")
    personality = autopilot
    if personality not in ("px4", "ardupilot"):
        raise ValueError(f"autopilot: {personality!r}, expected 'px4' or 'ardupilot'")
    check_zenoh_port(zenoh_port)
    ap_port, ob_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port or free_port(socket.SOCK_STREAM)}"
    perception_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"  # the direct links (see the module doc)
    start = np.asarray(scenario.start_enu_m, float)
    sections = sitl_sections(vehicle=vehicle, link_url=f"udpin://127.0.0.1:{ob_port}", autopilot=personality,
                             start="pilot" if pilot_start else "auto", takeoff_alt_m=float(max(start[2], 0.5)),
                             goal_tolerance_m=float(scenario.goal_tolerance_m), planner=planner,
                             planner_options=planner_options, connect=[endpoint, perception_ep], listen=[])
    write_checked_onboard_config(work / "onboard.toml", sections, overrides)
    say = progress or logger.info
    env = child_env(work / "home")
    py = sys.executable
    relay = MavlinkRelay(ap_port, ob_port) if any(f.kind in LINK_FAULTS for f in faults) else None
    send_port = relay.autopilot_side_port if relay else ob_port
    if relay:
        relay.start()
    fl = _Flight(work, env, [py, "-m", "flightstack.cli", "run", "--config", str(work / "onboard.toml")], nice,
                 personality, ap_port, relay)
    ap_dir = work / "autopilot"
    ob_rc: int | None = None
    hub: BusHub | None = None
    reporter: PhaseReporter | None = None
    perception_summary = work / "perception.json"
    try:
        hub = BusHub(endpoint, vehicle)
        reporter = PhaseReporter(hub, vehicle, scenario.goal_enu_m, say)
        say(f"sitl[{vehicle}]: starting {scenario.name} seed {seed} with {planner} (autopilot {personality}, "
            f"Zenoh {endpoint}, run folder {work})")
        fl.perception = fl.start("perception", [
            py, "-m", "flightstack.cli", "perception", "--scenario", scenario_name, "--seed", str(seed),
            "--vehicle", vehicle, "--zenoh-connect", endpoint, "--zenoh-listen", perception_ep, "--pose-source",
            "truth", "--rate-hz", str(PERCEPTION_RATE_HZ), "--summary", str(perception_summary),
            *(perception_args or [])], "perception.log")
        fl.autopilot = fl.start("autopilot", [
            py, "-m", "flightstack.cli", "sim-autopilot", "--personality", personality, "--listen-port", str(ap_port),
            "--send-port", str(send_port), "--seed", str(seed), "--start", str(start[0]), str(start[1]), "0.0",
            "--save", str(ap_dir), "--zenoh-connect", endpoint, "--zenoh-connect", perception_ep, "--vehicle",
            vehicle, "--truth-rate", str(TRUTH_RATE_HZ), *autopilot_args], "autopilot.log",
            nice_boost=AUTOPILOT_PRIORITY_BOOST)
        fl.start_onboard()
        ob_rc = _fly(fl, scenario, faults, pilot_start, personality, ap_port, reporter,
                     wall0 + (timeout_s if timeout_s is not None else scenario.time_limit_s + 60.0))
        reporter.poll()
    finally:
        fl.end_hogs()
        if fl.perception is not None and fl.perception.proc.poll() is None:
            fl.perception.proc.send_signal(signal.SIGCONT)
        bus_seen = stop_children(fl.children, hub)
        if relay is not None:
            relay.stop()
    assert fl.onboard is not None and fl.autopilot is not None and fl.perception is not None
    problems: list[str] = []
    ob_summary = _read_json(work / "onboard_summary.json", "onboard summary", fl.onboard, problems)
    ap_summary, traj = read_autopilot_record(ap_dir, fl.autopilot, problems)
    perception_out = _read_json(perception_summary, "perception summary", fl.perception, problems)
    verdict = analyse(scenario, ob_summary, ap_summary, traj)
    if reporter is not None:
        reporter.say(f"verdict: {'SUCCESS' if verdict.success else 'FAILED'} (goal reached {verdict.reached_goal}, "
                     f"collision {verdict.collision}, landed {verdict.landed}, onboard: {verdict.onboard_outcome})")
    if ob_rc not in (0, None) and ob_rc != ob_summary.get("exit_code"):
        problems.append(f"onboard exit code {ob_rc}; log tail:\n{fl.onboard.tail()}")
    return SitlResult(
        **verdict.to_dict(), bus_received=bus_seen, perception=perception_out, zenoh_endpoint=endpoint,
        scenario=scenario.name, seed=seed, planner=planner, onboard_rc=ob_rc, faults=fl.fault_log,
        problems=problems, wall_s=time.monotonic() - wall0, work_dir=str(work),
        relay=relay.counts if relay else None, autopilot_events=ap_summary.get("events", []),
        setpoint_t=traj.get("setpoint_t", np.zeros(0)).tolist(),
        onboard_transitions=ob_summary.get("transitions", []), onboard_commands=ob_summary.get("commands", []),
        phases=list(reporter.lines) if reporter is not None else [], scenario_obj=scenario,
        onboard_summary=ob_summary, trajectory=traj)


def _fly(fl: _Flight, scenario: Any, faults: list[Fault], pilot_start: bool, personality: str, ap_port: int,
         reporter: PhaseReporter, deadline: float) -> int:
    """Watch the flight until the onboard process exits (or the wall-clock ``deadline``): the pilot's start,
    the faults, the phase lines. Returns the onboard's exit code."""
    assert fl.onboard is not None and fl.autopilot is not None and fl.perception is not None
    schedule = FaultSchedule(faults)
    pilot_started = False
    track_t0: float | None = None
    while fl.onboard.proc.poll() is None and time.monotonic() < deadline:
        if fl.autopilot.proc.poll() is not None:
            logger.error("the mock autopilot exited early (rc %s)", fl.autopilot.proc.returncode)
            break
        if fl.perception.proc.poll() is not None:
            logger.error("the perception process exited early (rc %s)", fl.perception.proc.returncode)
            break
        reporter.poll()
        now = time.monotonic()
        if pilot_start and not pilot_started and fl.onboard.matched2_at is not None:
            pilot_started = True  # the pilot selects OFFBOARD, then arms (what a person does with the RC)
            fl.fault_log.append({"kind": "pilot-start", "arg": "OFFBOARD+arm", "t_after_track_s": None})
            send_pilot_mode(ap_port, "OFFBOARD", personality)
            time.sleep(0.3)
            send_pilot_arm(ap_port)
        if track_t0 is None and fl.onboard.matched_at is not None:
            track_t0 = fl.onboard.matched_at
        if track_t0 is not None:
            t_track = now - track_t0
            while (f := schedule.pop_due(t_track)) is not None:
                if fl.apply(f, t_track, now, schedule):
                    track_t0 = None  # faults after a restart count from the restarted process's tracking
                    break
        fl.restore_due(now, track_t0)
        time.sleep(0.02)
    if fl.onboard.proc.poll() is None:
        logger.warning("flight wall-clock limit reached: stopping the onboard process")  # deadline passed
        fl.onboard.terminate()
    rc = fl.onboard.wait(45.0)
    time.sleep(0.5)  # the autopilot records a little more ground truth after the onboard exits
    return rc

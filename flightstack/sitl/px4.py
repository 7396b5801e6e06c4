"""One SITL flight against real PX4 SITL (the SIH quadrotor) instead of the mock autopilot (:func:`run_px4_sitl`).

PX4 runs through :class:`sim.px4_sih.Px4Sih` (``PX4_SITL_DIR`` or ``sitl_dir``; one PX4 at a time: fixed ports).
The onboard process (``flightstack run --config``, the deployed configuration as in :mod:`flightstack.sitl.harness`)
talks to PX4's API link (PX4 sends to 127.0.0.1:14540 and listens on 14580: ``link.url =
udpin://127.0.0.1:14540``), with ``link.link_timeout_s = 3.0`` (PX4's 1 Hz heartbeat arrives with gaps up to 2.3 s
on a loaded machine, tools/results/px4_sitl/behaviour.md) unless ``--set`` says otherwise.

Frames. SIH's truth (HIL_STATE_QUATERNION, :class:`sim.px4_sih.TruthRecorder`) is metres from the true start; the
scenario's world puts the start at ``start_w = (start_x, start_y, 0)`` on the ground, so ``p_true_w = start_w +
truth``. PX4's local frame (the onboard's estimate frame) has its origin at the estimator's start, which is
0.02-0.7 m off the true start. Before the onboard starts, the first truth/estimate pair at rest (1 s mean of
LOCAL_POSITION_NED, received passively on 14540, and of the truth) gives the translation ``d0 = p_est - p_true_w``;
the mission (start, goal, reference, bounds, the file's obstacles) is written in PX4's local frame as ``world +
d0``. The judge uses the truth in the world frame and the scenario unshifted.

Perception (in this process, 10 Hz, the sensing box around the TRUE pose, published from the hub's session):

- ``estimate`` (default): a camera on the vehicle mapped with the vehicle's own estimate. Every obstacle point
  is ``p_est + R_est R_true^T (p_world - p_true)`` with ``(p_est, R_est)`` PX4's latest estimate
  (:class:`flightstack.sitl.px4_estimate.Px4Estimate`: LOCAL_POSITION_NED and ATTITUDE_QUATERNION at 50 Hz on
  PX4's GCS link, stamped at reception; not the onboard's bus state, which is stamped after the solve) and
  ``(p_true, R_true)`` the truth sample received nearest to it (the map moves with the estimate's drift). The
  rotation is kept: SIH's EKF2 yaw differs from the truth by 2-9 deg (p95 in flight), up to 38 deg in
  transients (wall flights, make_table.py): 0.4 m at 8 m range for 3 deg. The yaw error is recorded
  (``estimate_error.yaw_deg``).
- ``truth``: a prior map in the true world frame, expressed in the local frame through ``d0`` only: the
  estimate's error after the start counts in full.

Records (:func:`px4_record`): the estimate beside the truth (``estimate.npz``), PX4's console log and .ulg
(``px4/``), the estimate-error statistics, minimum alpha* by truth, ground contact in flight, the machine's load
and CPU steal.
"""

from __future__ import annotations

import dataclasses
import logging
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.sitl.hub import BusHub
from flightstack.sitl.machine import cpu_times, machine_info, usage_between
from flightstack.sitl.onboard_config import sitl_sections, write_checked_onboard_config
from flightstack.sitl.phases import PhaseReporter
from flightstack.sitl.processes import (
    AUTOPILOT_PRIORITY_BOOST,
    PERCEPTION_RATE_HZ,
    TRACK_PATTERN,
    Child,
    child_env,
    free_port,
    stop_children,
)
from flightstack.sitl.px4_estimate import Px4Estimate
from flightstack.sitl.px4_record import flight_record, truth_trajectory
from flightstack.sitl.result import SitlResult, analyse

logger = logging.getLogger(__name__)

PERCEPTION_FRAMES = ("estimate", "truth")
PX4_LINK_URL = "udpin://127.0.0.1:14540"
PX4_LINK_TIMEOUT_S = 3.0
ESTIMATE_MAX_AGE_S = 0.5


def shifted_scenario(scenario: Any, d_enu_m: np.ndarray) -> Any:
    """``scenario`` with everything translated by ``d_enu_m`` (the world expressed in PX4's local frame)."""
    d = np.asarray(d_enu_m, float).reshape(3)
    ref = scenario.reference
    ref2 = dataclasses.replace(ref, pos_enu_m=np.asarray(ref.pos_enu_m, float) + d)
    return dataclasses.replace(
        scenario, obstacles=[o.translated(d) for o in scenario.obstacles],
        start_enu_m=np.asarray(scenario.start_enu_m, float) + d, goal_enu_m=np.asarray(scenario.goal_enu_m, float) + d,
        reference=ref2, bounds_enu_m=np.asarray(scenario.bounds_enu_m, float) + d[None, :],
        waypoints_enu_m=np.asarray(scenario.waypoints_enu_m, float).reshape(-1, 3) + d[None, :])


def estimate_at_rest(px4: Any, start_w: np.ndarray, duration_s: float = 1.0, timeout_s: float = 10.0) -> dict[str, Any]:
    """The first truth/estimate pair: means over ``duration_s`` of PX4's LOCAL_POSITION_NED (received on the API
    link's port, sending nothing) and of the truth, before the onboard binds that port. Returns ``d0_enu_m`` =
    estimate - true world position, and the samples' counts."""
    from pymavlink.dialects.v20 import common as mavlink2

    from sim.px4_sih import API_SEND_PORT, HOST

    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    est: list[np.ndarray] = []
    tru: list[np.ndarray] = []
    t_end = time.monotonic() + timeout_s
    t_first: float | None = None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, API_SEND_PORT))
        s.settimeout(0.2)
        while time.monotonic() < t_end and (t_first is None or time.monotonic() - t_first < duration_s):
            try:
                data = s.recv(65535)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() != "LOCAL_POSITION_NED":
                    continue
                tr = px4.truth.pose_at(time.time())
                if tr is None:
                    continue
                t_first = t_first or time.monotonic()
                est.append(np.array([m.y, m.x, -m.z]))
                tru.append(start_w + tr[0])
    if not est:
        raise RuntimeError(f"px4-sitl: no LOCAL_POSITION_NED (with truth) on 127.0.0.1:{API_SEND_PORT} within "
                           f"{timeout_s:.0f} s: PX4 sends no estimate, cannot place the world in its local frame")
    e, t = np.mean(est, axis=0), np.mean(tru, axis=0)
    return {"d0_enu_m": (e - t).tolist(), "estimate_enu_m": e.tolist(), "truth_world_enu_m": t.tolist(),
            "n_samples": len(est), "estimate_spread_m": np.ptp(np.asarray(est), axis=0).tolist()}


class EstimateFramePerception:
    """The in-process perception of a PX4 flight and the estimate-vs-truth series (see the module docstring)."""

    def __init__(self, hub: BusHub, px4: Any, estimate: Px4Estimate, scenario: Any, start_w: np.ndarray,
                 d0: np.ndarray, frame: str, vehicle: str, seed: int) -> None:
        from flightstack.bus import ObstaclePublisher
        from sim.perception import PerceptionConfig, SimPerception
        from sim.truth import TruthPublisher

        self.hub, self.px4, self.est, self.start_w, self.d0, self.frame = hub, px4, estimate, start_w, d0, frame
        self.rows: list[tuple[float, ...]] = []  # t, est xyz, true-world xyz, est yaw, true yaw, dt
        self.n_stale = 0
        self._last_t: float | None = None
        self.publisher = ObstaclePublisher(hub.session, vehicle)
        self.truth_pub = TruthPublisher(hub.session, vehicle)  # SIH's truth on the bus (world frame), as the mock
        cfg = PerceptionConfig(vehicle=vehicle, rate_hz=PERCEPTION_RATE_HZ, sensing_box_m=scenario.sensing_box_m,
                               seed=seed)
        offset: Callable[[], tuple[np.ndarray, np.ndarray] | None] = (
            self._offset_estimate if frame == "estimate" else self._offset_d0)
        self.perception = SimPerception(scenario.obstacles, self.publisher, cfg, self._true_pose, offset=offset)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.perception.run, args=(self._stop,), name="px4-perception",
                                        daemon=True)
        self._rec_thread = threading.Thread(target=self._record, name="px4-estimate-rec", daemon=True)

    def start(self) -> None:
        self._thread.start()
        self._rec_thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3.0)
        self._rec_thread.join(timeout=3.0)
        self.publisher.close()
        self.truth_pub.close()

    def _true_pose(self) -> np.ndarray | None:
        last = self.px4.truth.latest()
        if last is None or time.time() - float(last["t"]) > ESTIMATE_MAX_AGE_S:
            return None
        return self.start_w + np.asarray(last["pos_enu_m"], float)

    def _pair(self) -> tuple[tuple[float, np.ndarray, np.ndarray], np.ndarray, np.ndarray, float] | None:
        """PX4's latest estimate ``(t, pos, quat)`` (if fresh), the true world position and attitude nearest its
        reception time, and their time difference."""
        est = self.est.latest(ESTIMATE_MAX_AGE_S)
        if est is None:
            return None
        tr = self.px4.truth.pose_at(est[0])
        if tr is None:
            return None
        return est, self.start_w + tr[0], tr[1], est[0] - tr[2]

    def _offset_estimate(self) -> tuple[np.ndarray, np.ndarray] | None:
        from flightstack.rotations import quat_to_rotation_matrix

        pair = self._pair()
        if pair is None:
            if self.est.n_pos == 0 or self.est.n_att == 0:
                return self._offset_d0()  # before PX4's first estimate here: the pair at rest (no planning yet)
            self.n_stale += 1
            return None
        (_, p_est, q_est), p_true_w, q_true, _ = pair
        R = quat_to_rotation_matrix(q_est) @ quat_to_rotation_matrix(q_true).T
        return R, p_est - R @ p_true_w

    def _offset_d0(self) -> tuple[np.ndarray, np.ndarray]:
        return np.eye(3), self.d0

    def _record(self) -> None:
        from flightstack.rotations import yaw_from_quat

        while not self._stop.wait(0.05):
            last = self.px4.truth.latest()
            if last is not None:
                try:
                    self.truth_pub.publish(self.start_w + np.asarray(last["pos_enu_m"], float), last["vel_enu_mps"],
                                           last["quat_wxyz"], float(last["t"]))
                except Exception as exc:  # noqa: BLE001 - a closed session at shutdown: keep recording
                    logger.debug("truth publish failed: %s", exc)
            pair = self._pair()
            if pair is None or pair[0][0] == self._last_t:
                continue
            (t_est, p_est, q_est), p_true_w, q_true, dt = pair
            self._last_t = t_est
            self.rows.append((t_est, *p_est, *p_true_w, float(yaw_from_quat(q_est)), float(yaw_from_quat(q_true)), dt))

    def series(self) -> dict[str, np.ndarray]:
        a = np.asarray(self.rows, float).reshape(-1, 10)
        return {"t": a[:, 0], "estimate_local_enu_m": a[:, 1:4], "truth_world_enu_m": a[:, 4:7],
                "estimate_world_enu_m": a[:, 1:4] - self.d0[None, :], "yaw_estimate_rad": a[:, 7],
                "yaw_truth_rad": a[:, 8], "pair_dt_s": a[:, 9], "d0_enu_m": self.d0}


def run_px4_sitl(scenario_name: str, seed: int, *, planner: str, planner_options: dict[str, Any],
                 overrides: dict[str, Any], work: Path, timeout_s: float | None, sitl_dir: str | None = None,
                 perception_frame: str = "estimate", nice: int = 0, vehicle: str = "uav1", zenoh_port: int = 7447,
                 progress: Callable[[str], None] | None = None) -> SitlResult:
    """Fly one mission against real PX4 SIH in ``work``; returns its :class:`SitlResult` (``px4`` holds the PX4
    record). Raises :class:`sim.px4_sih.Px4SitlMissing` without a PX4 build, ``ValueError`` on bad options."""
    from flightstack.onboard.mission import mission_from_scenario, save_mission
    from sim.px4_sih import Px4Sih, px4_sitl_dir
    from sim.world import make_scenario

    if perception_frame not in PERCEPTION_FRAMES:
        raise ValueError(f"perception_frame: {perception_frame!r}, expected one of {PERCEPTION_FRAMES}")
    sitl = px4_sitl_dir(sitl_dir)  # fails at once, naming PX4_SITL_DIR and the kit
    wall0 = time.monotonic()
    say = progress or logger.info
    scenario = make_scenario(scenario_name, seed)
    work.mkdir(parents=True, exist_ok=True)
    start_w = np.array([scenario.start_enu_m[0], scenario.start_enu_m[1], 0.0])
    endpoint = f"tcp/127.0.0.1:{zenoh_port or free_port(socket.SOCK_STREAM)}"
    cpu0, load0 = cpu_times(), machine_info()
    px4 = Px4Sih(sitl, log_dir=work / "px4", nice=max(-20, nice - AUTOPILOT_PRIORITY_BOOST))  # its own processor
    say(f"sitl[{vehicle}]: starting PX4 SIH from {sitl} ({scenario.name} seed {seed}, perception frame "
        f"{perception_frame}, run folder {work})")
    problems: list[str] = []
    children: list[Child] = []
    hub: BusHub | None = None
    percep: EstimateFramePerception | None = None
    est = Px4Estimate()
    onboard: Child | None = None
    ob_rc: int | None = None
    rest: dict[str, Any] = {}
    reporter: PhaseReporter | None = None
    bus_seen: dict[str, Any] | None = None
    try:
        px4.start()
        say(f"sitl[{vehicle}]: PX4 ready after {px4.ready_after_s:.1f} s")
        rest = estimate_at_rest(px4, start_w)
        d0 = np.asarray(rest["d0_enu_m"], float)
        say(f"sitl[{vehicle}]: PX4 local origin: estimate - truth at rest = {np.round(d0, 3).tolist()} m (ENU); "
            "the mission is written in PX4's local frame")
        local = shifted_scenario(scenario, d0)
        save_mission(mission_from_scenario(local), work / "mission.json")
        sections = sitl_sections(vehicle=vehicle, link_url=PX4_LINK_URL, autopilot="px4", start="auto",
                                 takeoff_alt_m=float(max(scenario.start_enu_m[2], 0.5) + d0[2]),
                                 goal_tolerance_m=float(scenario.goal_tolerance_m), planner=planner,
                                 planner_options=planner_options, connect=[endpoint], listen=[],
                                 extra={"link": {"link_timeout_s": PX4_LINK_TIMEOUT_S}})
        write_checked_onboard_config(work / "onboard.toml", sections, overrides)
        hub = BusHub(endpoint, vehicle)
        reporter = PhaseReporter(hub, vehicle, local.goal_enu_m, say)
        est.start()  # after Px4Sih's readiness wait has released the GCS port
        percep = EstimateFramePerception(hub, px4, est, scenario, start_w, d0, perception_frame, vehicle, seed)
        percep.start()
        onboard = Child("onboard", [sys.executable, "-m", "flightstack.cli", "run", "--config",
                                    str(work / "onboard.toml")], child_env(work / "home"), work / "onboard.log",
                        watch=TRACK_PATTERN, nice=nice)
        children.append(onboard)
        deadline = wall0 + (timeout_s if timeout_s is not None else scenario.time_limit_s + 90.0)
        while onboard.proc.poll() is None and time.monotonic() < deadline:
            if not px4.alive():
                problems.append(f"px4 exited during the flight (see {px4.console_log})")
                break
            reporter.poll()
            time.sleep(0.05)
        if onboard.proc.poll() is None:
            logger.warning("flight wall-clock limit reached: stopping the onboard process")
            onboard.terminate()
        ob_rc = onboard.wait(45.0)
        reporter.poll()
        time.sleep(1.0)  # a little more truth after the onboard exits (the vehicle settles)
    finally:
        if percep is not None:
            percep.stop()
        est.stop()
        bus_seen = stop_children(children, hub)
        px4.stop()
    cpu1 = cpu_times()
    return _result(scenario, seed, planner, work, px4, percep, rest, onboard, ob_rc, problems, bus_seen, reporter,
                   endpoint, wall0, perception_frame, {**load0, **usage_between(cpu0, cpu1)})


def _result(scenario: Any, seed: int, planner: str, work: Path, px4: Any, percep: EstimateFramePerception | None,
            rest: dict[str, Any], onboard: Child | None, ob_rc: int | None, problems: list[str],
            bus_seen: dict[str, Any] | None, reporter: PhaseReporter | None, endpoint: str, wall0: float,
            frame: str, machine: dict[str, Any]) -> SitlResult:
    import json

    ob_summary: dict[str, Any] = {}
    try:
        ob_summary = json.loads((work / "onboard_summary.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        problems.append(f"onboard summary missing ({exc}); onboard log tail:\n{onboard.tail() if onboard else ''}")
    start_w = np.array([scenario.start_enu_m[0], scenario.start_enu_m[1], 0.0])
    traj, t0_mono, landed = truth_trajectory(px4.truth_arrays() if len(px4.truth) else None, start_w)
    ap_summary = {"monotonic_start_s": t0_mono, "events": [],
                  "final": {"landed_state": "ON_GROUND" if landed else "IN_AIR", "source": "SIH truth"}}
    verdict = analyse(scenario, ob_summary, ap_summary, traj)
    series = percep.series() if percep is not None else {}
    if series:
        with open(work / "estimate.npz", "wb") as f:
            np.savez(f, **series)
    rec = flight_record(scenario, traj, series, ob_summary, verdict, frame=frame, rest=rest, machine=machine,
                        px4=px4, perception=percep.perception.summary() if percep else {},
                        n_stale=percep.n_stale if percep else 0, estimate_counts=percep.est.counts() if percep else {})
    # the clocks, to re-analyse the flight from its files (truth t = 0 on the monotonic clock; the track start on it)
    rec["clock"] = {"truth_t0_monotonic_s": t0_mono, "track_start_autopilot_t_s": verdict.track_start_autopilot_t_s}
    (work / "px4_record.json").write_text(json.dumps(rec, indent=1, default=float))
    if reporter is not None:
        reporter.say(f"verdict: {'SUCCESS' if verdict.success else 'FAILED'} (goal reached {verdict.reached_goal}, "
                     f"collision {verdict.collision}, landed {verdict.landed}, onboard: {verdict.onboard_outcome}; "
                     f"min alpha* {rec['min_alpha_truth']}, ground contact in flight "
                     f"{rec['ground_contact_in_flight']})")
    if ob_rc not in (0, None) and ob_rc != ob_summary.get("exit_code"):
        problems.append(f"onboard exit code {ob_rc}; log tail:\n{onboard.tail() if onboard else ''}")
    return SitlResult(
        **verdict.to_dict(), bus_received=bus_seen, perception={"frame": frame, **rec["perception"]},
        zenoh_endpoint=endpoint, scenario=scenario.name, seed=seed, planner=planner, onboard_rc=ob_rc, faults=[],
        problems=problems, wall_s=time.monotonic() - wall0, work_dir=str(work), relay=None, autopilot_events=[],
        setpoint_t=[], onboard_transitions=ob_summary.get("transitions", []),
        onboard_commands=ob_summary.get("commands", []), phases=list(reporter.lines) if reporter else [],
        px4=rec, scenario_obj=scenario, onboard_summary=ob_summary, trajectory=traj)

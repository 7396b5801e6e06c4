"""A fleet SITL flight (`flightstack sitl --fleet crossing`): two vehicles on crossing routes, each with its own
mock autopilot, perception and onboard process, on one Zenoh session; judged on both autopilots' ground truth.

Processes (all on 127.0.0.1): per vehicle ``uav1``, ``uav2`` a mock PX4 autopilot (own UDP ports, own ground-truth
feed), a perception process (the world's obstacles in the sensing box around that vehicle's TRUE pose) and an
onboard process (``flightstack run``) with ``[fleet] enabled``: it publishes its state and plans and, with
``avoid_vehicles`` (default), plans around the other vehicle as a box moving along the other's latest plan.

Zenoh: the hub (:class:`flightstack.sitl.hub.BusHub`) listens on ``tcp/127.0.0.1:<zenoh_port>``; as in the
single-vehicle SITL, the processes that exchange data also link directly (gossip scouting is off): each
perception listens on its own port (its autopilot and onboard connect), and uav1's onboard listens on a port that
uav2's onboard connects to (plans and states both ways).

Start: both onboard processes use ``mission.start = "pilot"``; when both wait for the pilot, this process (as
the pilot's ground station) selects OFFBOARD and arms both autopilots at the same time, so both take off and
start their references together and the routes cross at the same time (reference time ``crossing_time_s``).

Judgement per vehicle: :func:`flightstack.sitl.result.analyse` (goal reached, landed, no collision with the
world's obstacles by the exact scale test). Between the vehicles (:func:`vehicle_separation`): both trajectories
on the common monotonic clock, sampled at 50 Hz; the centre distance, and the exact test that the bodies keep
``clearance_m``: every part of one vehicle against every part of the other grown by ``clearance_m`` (faces pushed
out), ``alpha* >= 1`` (:func:`flightstack.collision.min_scale_batch`, exact LPs below 1); alpha* >= 1 against the
grown part certifies a Euclidean distance >= clearance_m.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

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
from flightstack.sitl.relay import send_pilot_arm, send_pilot_mode
from flightstack.sitl.result import analyse, autopilot_t0_monotonic, plan_in_force_at

logger = logging.getLogger(__name__)

FLEET_SCENARIOS = ("crossing",)
VEHICLES = ("uav1", "uav2")
DEFAULT_CLEARANCE_M = 0.2


def crossing_scenarios(speed_mps: float = 1.0, half_length_m: float = 4.0, alt_m: float = 1.5) -> tuple[list, list]:
    """Two scenarios crossing at the origin at the same reference time (uav1 east along y = 0, uav2 north along
    x = 0), and the shared world (one pillar off both routes). Returns ``(scenarios, obstacles)``."""
    from flightstack.geometry import Polytope
    from sim.world import Scenario, spline_reference

    pillar = Polytope.box((0.3, 0.3, 1.5), (2.5, 2.5, 1.5), name="pillar")
    obstacles = [pillar]
    duration = 2 * half_length_m / speed_mps
    out = []
    for name, a, b in (("uav1", (-half_length_m, 0.0), (half_length_m, 0.0)),
                       ("uav2", (0.0, -half_length_m), (0.0, half_length_m))):
        start = np.array([a[0], a[1], alt_m])
        goal = np.array([b[0], b[1], alt_m])
        ref = spline_reference(np.stack([start, goal]), duration)
        out.append(Scenario(name=f"crossing-{name}", seed=0, obstacles=list(obstacles), start_enu_m=start,
                            goal_enu_m=goal, reference=ref,
                            bounds_enu_m=np.array([[-6.0, -6.0, 0.0], [6.0, 6.0, 4.0]]),
                            time_limit_s=duration + 12.0, goal_tolerance_m=0.5,
                            waypoints_enu_m=np.stack([start, goal]),
                            description=f"{name}: {2 * half_length_m:.0f} m straight, crossing the other vehicle's "
                                        f"route at the origin at t = {0.5 * duration:.1f} s"))
    return out, obstacles


def reference_crossing_time_s(scenarios: list) -> float:
    """Reference time at which the two references are closest."""
    a, b = scenarios[0].reference, scenarios[1].reference
    t = np.linspace(0.0, min(a.duration_s, b.duration_s), 401)
    pa = np.stack([np.interp(t, a.t_s, a.pos_enu_m[:, k]) for k in range(3)], 1)
    pb = np.stack([np.interp(t, b.t_s, b.pos_enu_m[:, k]) for k in range(3)], 1)
    return float(t[int(np.argmin(np.linalg.norm(pa - pb, axis=1)))])


def vehicle_separation(trajs: list[dict[str, np.ndarray]], t0_mono: list[float], parts: list, *,
                       clearance_m: float = DEFAULT_CLEARANCE_M, rate_hz: float = 50.0) -> dict[str, Any]:
    """Separation of two flown trajectories (autopilot ground truth ``t``, ``pos_enu``, ``quat_wxyz``; ``t0_mono``
    the monotonic time of each autopilot's t = 0). Exact: at every 1/rate_hz sample where the centres are closer
    than the two bodies' radii plus ``clearance_m``, every part pair by min_scale_batch against the other's part
    grown by ``clearance_m``. Returns the minimum centre distance (and when), the minimum alpha* (grown parts; < 1 = the
    clearance was violated), whether the bodies touched (alpha* < 1 against the true parts) and counts."""
    from flightstack.collision import min_scale_batch
    from flightstack.geometry import Polytope
    from sim.judge import quat_wxyz_to_rotation

    a, b = trajs
    lo = max(a["t"][0] + t0_mono[0], b["t"][0] + t0_mono[1])
    hi = min(a["t"][-1] + t0_mono[0], b["t"][-1] + t0_mono[1])
    if not (len(a["t"]) and len(b["t"])) or hi <= lo:
        return {"ok": False, "message": "no common flight time", "min_center_distance_m": None}
    tm = np.arange(lo, hi, 1.0 / rate_hz)

    def at(tr: dict[str, np.ndarray], t0: float) -> tuple[np.ndarray, np.ndarray]:
        t = tr["t"] + t0
        p = np.stack([np.interp(tm, t, tr["pos_enu"][:, k]) for k in range(3)], 1)
        q = np.stack([np.interp(tm, t, tr["quat_wxyz"][:, k]) for k in range(4)], 1)
        return p, q / np.linalg.norm(q, axis=1, keepdims=True)

    pa, qa = at(a, t0_mono[0])
    pb, qb = at(b, t0_mono[1])
    dist = np.linalg.norm(pa - pb, axis=1)
    k_min = int(np.argmin(dist))
    r_body = max(float(np.linalg.norm(p.vertices(), axis=1).max()) for p in parts)
    near = np.flatnonzero(dist < 2 * r_body + clearance_m + 1e-9)
    Ra, Rb = quat_wxyz_to_rotation(qa), quat_wxyz_to_rotation(qb)
    # in b's body frame (alpha* is invariant under a rigid motion): a's pose relative to b, b's parts static
    R_rel = np.einsum("kba,kbc->kac", Rb[near], Ra[near])
    p_rel = np.einsum("kba,kb->ka", Rb[near], pa[near] - pb[near])
    grown = [Polytope(p.A, p.b + clearance_m, center=p.center, name=p.name) for p in parts]
    min_alpha = min_alpha_true = math.inf
    worst_t = None
    if near.size:
        al = min_scale_batch(parts, grown, R_rel, p_rel, exact_below=1.0).min(axis=(0, 1))  # (K,), exact below 1
        min_alpha = float(al.min())
        worst_t = float(tm[near[int(np.argmin(al))]] - lo)
        bad = np.flatnonzero(al < 1.0)
        if bad.size:
            min_alpha_true = float(min_scale_batch(parts, parts, R_rel[bad], p_rel[bad], exact_below=1.0).min())
    return {
        "ok": bool(min_alpha >= 1.0),
        "clearance_m": float(clearance_m),
        "min_center_distance_m": float(dist[k_min]),
        "min_center_distance_t_s": float(tm[k_min] - lo),
        "min_alpha_grown": float(min_alpha) if math.isfinite(min_alpha) else None,
        "worst_t_s": worst_t,
        "bodies_touched": bool(min_alpha_true < 1.0),
        "min_alpha_true": float(min_alpha_true) if math.isfinite(min_alpha_true) else None,
        "n_samples": int(tm.size),
        "n_checked": int(near.size),
        "time_axis": "seconds from the start of the common ground-truth interval (monotonic clock)",
        "t0_monotonic_s": float(lo),
    }


def run_sitl_fleet(scenario_name: str, *, work: Path, planner: str = "scale_admm",
                   planner_options: dict[str, Any] | None = None, avoid_vehicles: bool = True,
                   overrides: dict[str, Any] | None = None, timeout_s: float | None = None, nice: int = 0,
                   zenoh_port: int = 0, clearance_m: float = DEFAULT_CLEARANCE_M, seed: int = 0,
                   progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Fly the two-vehicle ``scenario_name`` (``crossing``) in ``work``; returns the result (per-vehicle
    :func:`~flightstack.sitl.result.analyse` verdicts under ``vehicles``, ``separation``, ``success``).
    ``progress(line)`` hears each vehicle's phases as they happen (default: the log).

    Raises:
        ValueError: unknown scenario, bad overrides / onboard config, a port outside 0..65535.
    """
    from flightstack.geometry.robot import quadrotor_body
    from flightstack.onboard.mission import mission_from_scenario, save_mission

    if scenario_name not in FLEET_SCENARIOS:
        raise ValueError(f"--fleet {scenario_name!r}: expected one of {', '.join(FLEET_SCENARIOS)}")
    check_zenoh_port(zenoh_port)
    wall0 = time.monotonic()
    scenarios, obstacles = crossing_scenarios()
    t_cross = reference_crossing_time_s(scenarios)
    work.mkdir(parents=True, exist_ok=True)
    (work / "world.json").write_text(json.dumps({"schema": "flightstack.world/1", "scenario": scenario_name,
                                                 "obstacles": [{"name": o.name, **o.to_dict()} for o in obstacles]}))
    endpoint = f"tcp/127.0.0.1:{zenoh_port or free_port(socket.SOCK_STREAM)}"
    fleet_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"  # uav1's onboard listens, uav2's connects
    env = child_env(work / "home")
    py = sys.executable
    setups = []
    for k, (v, sc) in enumerate(zip(VEHICLES, scenarios, strict=True)):
        d = work / v
        d.mkdir(parents=True, exist_ok=True)
        save_mission(mission_from_scenario(sc), d / "mission.json")
        ap_port, ob_port = free_port(), free_port()
        perc_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        sections = sitl_sections(vehicle=v, link_url=f"udpin://127.0.0.1:{ob_port}", autopilot="px4", start="pilot",
                                 takeoff_alt_m=float(sc.start_enu_m[2]), goal_tolerance_m=float(sc.goal_tolerance_m),
                                 planner=planner, planner_options=dict(planner_options or {}),
                                 connect=[endpoint, perc_ep] + ([fleet_ep] if k else []),
                                 listen=[] if k else [fleet_ep],
                                 extra={"fleet": {"enabled": True, "avoid_vehicles": bool(avoid_vehicles)}})
        write_checked_onboard_config(d / "onboard.toml", sections, overrides or {}, label=v)
        setups.append({"vehicle": v, "dir": d, "scenario": sc, "ap_port": ap_port, "ob_port": ob_port,
                       "perc_ep": perc_ep})
    children = []
    hub = None
    ob_rcs: dict[str, int | None] = {}
    events: list[dict[str, Any]] = []
    say = progress or logger.info
    reporters: list[PhaseReporter] = []
    try:
        hub = BusHub(endpoint, VEHICLES[0])
        reporters = [PhaseReporter(hub, s["vehicle"], s["scenario"].goal_enu_m, say) for s in setups]
        for s in setups:
            v, d, sc = s["vehicle"], s["dir"], s["scenario"]
            s["perception"] = Child(f"perception-{v}", [
                py, "-m", "flightstack.cli", "perception", "--world", str(work / "world.json"), "--vehicle", v,
                "--zenoh-connect", endpoint, "--zenoh-listen", s["perc_ep"], "--pose-source", "truth",
                "--rate-hz", str(PERCEPTION_RATE_HZ), "--summary", str(d / "perception.json")],
                env, d / "perception.log", nice=nice)
            s["autopilot"] = Child(f"autopilot-{v}", [
                py, "-m", "flightstack.cli", "sim-autopilot", "--listen-port", str(s["ap_port"]),
                "--send-port", str(s["ob_port"]), "--seed", str(seed), "--start", str(sc.start_enu_m[0]),
                str(sc.start_enu_m[1]), "0.0", "--save", str(d / "autopilot"), "--zenoh-connect", endpoint,
                "--zenoh-connect", s["perc_ep"], "--vehicle", v, "--truth-rate", str(TRUTH_RATE_HZ),
                # one ground station starts both: with PX4's 1 Hz beats each onboard would learn of its start up to
                # 1 s apart (the beats' phases differ), and the crossing's geometry would depend on that phase
                "--heartbeat-on-change"],
                env, d / "autopilot.log", nice=nice - AUTOPILOT_PRIORITY_BOOST)
            s["onboard"] = Child(f"onboard-{v}", [py, "-m", "flightstack.cli", "run", "--config",
                                                  str(d / "onboard.toml")],
                                 env, d / "onboard.log", watch=TRACK_PATTERN, watch2=PILOT_WAIT_PATTERN, nice=nice)
            children += [s["perception"], s["autopilot"], s["onboard"]]
        limit = timeout_s if timeout_s is not None else max(sc.time_limit_s for sc in scenarios) + 60.0
        deadline = wall0 + limit
        started = False
        track_t0: float | None = None
        while any(s["onboard"].proc.poll() is None for s in setups) and time.monotonic() < deadline:
            dead = [c.name for c in children if c.proc.poll() is not None and not c.name.startswith("onboard")]
            if dead:
                logger.error("fleet SITL: %s exited early", ", ".join(dead))
                events.append({"event": "exited early", "who": dead})
                break
            for rep in reporters:
                rep.poll()
            if not started and all(s["onboard"].matched2_at is not None for s in setups):
                started = True  # the pilot's ground station: OFFBOARD, then arm, both vehicles together
                for s in setups:
                    send_pilot_mode(s["ap_port"], "OFFBOARD")
                time.sleep(0.3)
                for s in setups:
                    send_pilot_arm(s["ap_port"])
                events.append({"event": "pilot start (OFFBOARD + arm) sent to both", "t_s": time.monotonic() - wall0})
            ts = [s["onboard"].matched_at for s in setups]
            if track_t0 is None and all(t is not None for t in ts):
                track_t0 = max(ts)
                events.append({"event": "both tracking", "t_s": track_t0 - wall0,
                               "track_start_offset_s": float(abs(ts[0] - ts[1]))})
            time.sleep(0.02)
        for s in setups:
            if s["onboard"].proc.poll() is None:
                s["onboard"].terminate()
        for s in setups:
            ob_rcs[s["vehicle"]] = s["onboard"].wait(45.0)
        time.sleep(0.5)  # the autopilots record a little more ground truth
        for rep in reporters:
            rep.poll()
    finally:
        bus_seen = stop_children(children, hub)
    vehicles: dict[str, Any] = {}
    ob_of: dict[str, dict[str, Any]] = {}  # the onboard summaries
    trajs, t0s = [], []
    problems: list[str] = []
    for s in setups:
        v, d = s["vehicle"], s["dir"]
        ob: dict[str, Any] = {}
        ap: dict[str, Any] = {}
        traj: dict[str, np.ndarray] = {"t": np.zeros(0), "pos_enu": np.zeros((0, 3)), "quat_wxyz": np.zeros((0, 4))}
        try:
            ob = json.loads((d / "onboard_summary.json").read_text())
        except (OSError, json.JSONDecodeError) as exc:
            problems.append(f"{v}: onboard summary missing ({exc}); log tail:\n{s['onboard'].tail()}")
        try:
            ap = json.loads((d / "autopilot" / "autopilot.json").read_text())
            with np.load(d / "autopilot" / "trajectory.npz") as z:
                traj = {k: z[k] for k in z.files}
        except (OSError, json.JSONDecodeError, ValueError) as exc:
            problems.append(f"{v}: autopilot record missing ({exc}); log tail:\n{s['autopilot'].tail()}")
        r = analyse(s["scenario"], ob, ap, traj).to_dict()
        r["onboard_rc"] = ob_rcs.get(v)
        r["fleet"] = ob.get("fleet")
        r["plans"] = ob.get("plans")
        r["work_dir"] = str(d)
        vehicles[v] = r
        ob_of[v] = ob
        t0, _src = autopilot_t0_monotonic(ap, ob)
        trajs.append(traj)
        t0s.append(t0)
    if all(t is not None for t in t0s) and all(len(t["t"]) for t in trajs):
        sep = vehicle_separation(trajs, t0s, quadrotor_body(), clearance_m=clearance_m)
    else:
        sep = {"ok": False, "message": "missing ground truth or clock alignment", "min_center_distance_m": None}
        problems.append("separation not computed: missing ground truth or clock alignment")
    if not sep.get("ok") and sep.get("worst_t_s") is not None:  # the contact attributed, per vehicle
        t_c = float(sep["t0_monotonic_s"]) + float(sep["worst_t_s"])
        sep["contact_cause"] = {v: plan_in_force_at(ob_of[v], t_c) for v in ob_of}
    flown = all(vehicles[v]["success"] for v in VEHICLES)
    return {
        "scenario": scenario_name, "avoid_vehicles": bool(avoid_vehicles), "vehicles": vehicles,
        "separation": sep, "success": bool(flown and sep.get("ok") and not problems),
        "reference_crossing_time_s": t_cross, "zenoh_endpoint": endpoint, "bus_received": bus_seen,
        "events": events, "problems": problems, "wall_s": time.monotonic() - wall0, "work_dir": str(work),
        "phases": [line for rep in reporters for line in rep.lines],
    }


def fleet_summary_text(r: dict[str, Any]) -> str:
    sep = r["separation"]
    lines = [f"sitl --fleet {r['scenario']} (avoid_vehicles={r['avoid_vehicles']}): "
             f"{'SUCCESS' if r['success'] else 'FAILED'} in {r['wall_s']:.1f} s"]
    for v, x in r["vehicles"].items():
        lines.append(f"  {v}: goal reached {x['reached_goal']}, landed {x['landed']}, collision {x['collision']}, "
                     f"outcome {x['onboard_outcome']}, loop misses {x['deadline_misses']}/{x['loop_iterations']}")
    if sep.get("min_center_distance_m") is not None:
        lines.append(f"  vehicles: min centre distance {sep['min_center_distance_m']:.2f} m; clearance "
                     f"{sep['clearance_m']:.2f} m {'kept' if sep['ok'] else 'VIOLATED'}"
                     f" (min alpha* vs grown parts {sep['min_alpha_grown']}); bodies touched: {sep['bodies_touched']}")
    return "\n".join(lines)

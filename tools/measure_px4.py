"""Measure real PX4 SITL (SIH) on the behaviours our mock autopilot (sim/autopilot.py) should reproduce.

    PX4_SITL_DIR=/path/to/px4-sitl .venv/bin/python tools/measure_px4.py [--runs 2] [--out tools/results/px4_sitl]

Per run, two PX4 boots (each from a fresh rootfs, :class:`sim.px4_sih.Px4Sih`):

A. pymavlink on the API link (:class:`sim.px4_link.Px4ApiLink`): message rates and heartbeat intervals
   idle; the OFFBOARD entry rule (0, 1, 2, 5 setpoints at 20 Hz right before DO_SET_MODE, and one setpoint
   0.5 s / 1.5 s before it; COMMAND_ACK results); then the MAVSDK example's sequence (arm; one setpoint at
   the current position; DO_SET_MODE OFFBOARD at once; the setpoint repeated at 20 Hz), climb 1.5 m, turn
   to face east and move 1 m north, land: arm-ACK -> armed-heartbeat lag, landed-state sequence, rates and
   heartbeat intervals in flight, ODOMETRY frames, local origin vs the true start, estimate error vs SIH
   truth, the heartbeat's mode after disarm, EVENT messages (raw ids and arguments).
B. MAVSDK 4.x itself (in-process, udpin://127.0.0.1:14540) running the official example's pattern
   (examples/offboard_position_ned.py: arm, set_position_ned(0, 0, 0, 0), offboard.start() at once), to
   1.5 m and land: accepted or not, the climb and landing by SIH truth.

Writes ``behaviour.json`` (every run, with metadata) and ``behaviour.md`` (tables) under ``--out``.
Each wait is bounded; one run takes about 1.5-2 min.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import logging
import math
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sim import px4_stats  # noqa: E402
from sim.px4_link import LANDED_STATE, CommandAck, Px4ApiLink, px4_mode_name  # noqa: E402
from sim.px4_sih import Px4Sih, px4_sitl_dir  # noqa: E402

log = logging.getLogger("measure_px4")
PX4_COMMIT_EXPECTED = "a70a558393"
MAV_RESULT = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
              5: "IN_PROGRESS", 6: "CANCELLED", None: "NO_ACK"}
CLIMB_M = 1.5


# ---------------------------------------------------------------------- metadata
def _git(cwd: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _cpu_times() -> list[int]:
    return [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]


def _cpu_share(t0: list[int], t1: list[int]) -> dict[str, float]:
    d = np.subtract(t1, t0).astype(float)
    tot = max(d.sum(), 1.0)  # user nice system idle iowait irq softirq steal
    return {"busy": round(1.0 - (d[3] + d[4]) / tot, 3), "steal": round(d[7] / tot, 3) if len(d) > 7 else 0.0}


def metadata(sitl: Path) -> dict[str, Any]:
    model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                  if ln.startswith("model name")), None)
    return {
        "timestamp_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": _git(ROOT, "rev-parse", "HEAD"),
        "git_dirty": bool(_git(ROOT, "status", "--porcelain")),
        "px4_commit": _git(sitl / "PX4", "rev-parse", "HEAD"),
        "px4_commit_expected": PX4_COMMIT_EXPECTED,
        "px4_describe": _git(sitl / "PX4", "describe", "--tags", "--always"),
        "px4_sitl_dir": str(sitl),
        "machine": {"hostname": platform.node(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "cpu_model": model, "python": platform.python_version()},
        "loadavg_start": [round(v, 2) for v in os.getloadavg()],
    }


# ---------------------------------------------------------------------- statistics
# ---------------------------------------------------------------------- run A: pymavlink
def _next_heartbeats(link: Px4ApiLink, after: float, n: int = 2, timeout_s: float = 2.5) -> list[tuple]:
    link.wait_for(lambda: sum(1 for h in link.rec.heartbeats if h[0] > after) >= n, timeout_s)
    return [h for h in link.rec.heartbeats if h[0] > after][:n]


def _acks(ack: CommandAck) -> list[str]:
    return [MAV_RESULT.get(r, str(r)) for r in ack.results] or ["NO_ACK"]


def _lag_to_heartbeat(link: Px4ApiLink, ack: CommandAck, pred: Any) -> float | None:
    """Seconds from the first ACK to the first later heartbeat for which ``pred(hb)`` holds (2.5 s at most)."""
    if ack.t_ack is None:
        return None
    t0 = ack.t_ack
    link.wait_for(lambda: any(pred(h) for h in link.rec.heartbeats if h[0] > t0), 2.5)
    hb = next((h for h in link.rec.heartbeats if h[0] > t0 and pred(h)), None)
    return None if hb is None else round(hb[0] - t0, 3)


def _offboard_trial(link: Px4ApiLink, rng: np.random.Generator, n_setpoints: int, wait_before_s: float, *,
                    armed: bool, settle_s: float = 1.0) -> dict[str, Any]:
    """Armed (``settle_s`` after the arm ACK) or disarmed: n setpoints at 20 Hz, a ``wait_before_s`` pause,
    DO_SET_MODE OFFBOARD; armed, the 20 Hz stream then goes on for 1.2 s (as MAVSDK's does). The setpoints
    are velocity setpoints 0.5 m/s down (offboardCheck.cpp treats every setpoint kind alike), so the vehicle
    stays on the ground whatever the height estimate does; should it lift off anyway, it is landed and
    waited for (``lifted_off``). Records every ACK, the mode in
    the next two heartbeats, the ACK -> heartbeat lags; then back to AUTO.LOITER, disarmed. Random pauses
    (0-1 s) keep the commands out of step with PX4's 1 Hz heartbeat."""
    time.sleep(1.2 + rng.uniform(0.0, 1.0))  # > COM_OF_LOSS_T (1 s): the previous trial's setpoints are stale
    out: dict[str, Any] = {"armed": armed, "settle_after_arm_s": settle_s if armed else None,
                           "setpoints_before": n_setpoints, "wait_after_last_setpoint_s": wait_before_s}
    if armed:
        arm = link.arm()
        out["arm_acks"] = _acks(arm)
        out["arm_ack_to_armed_heartbeat_s"] = _lag_to_heartbeat(link, arm, lambda h: h[1] & 128)
        time.sleep(max(0.0, (arm.t_ack or arm.t_send) + settle_s - time.monotonic()))
    t_last = time.monotonic()
    for i in range(n_setpoints):
        if i:
            time.sleep(0.05)
        link.send_velocity_ned(0.0, 0.0, 0.5, 0.0)
        t_last = time.monotonic()
    time.sleep(max(0.0, t_last + wait_before_s - time.monotonic()))
    mode = link.set_mode("OFFBOARD")
    if armed and n_setpoints:
        link.set_velocity_ned(0.0, 0.0, 0.5, 0.0)
    out["acks"] = _acks(mode)
    out["ack"] = out["acks"][-1]
    out["ack_latency_s"] = [round(t - mode.t_send, 4) for t in mode.times]
    t0 = mode.t_ack or mode.t_send
    link.wait_for(lambda: sum(1 for h in link.rec.heartbeats if h[0] > t0) >= 2, 2.5)
    hb = [h for h in link.rec.heartbeats if h[0] > t0][:2]
    out["mode_next_heartbeats"] = [px4_mode_name(h[2]) for h in hb]
    if "OFFBOARD" in out["mode_next_heartbeats"]:
        out["ack_to_offboard_heartbeat_s"] = _lag_to_heartbeat(link, mode, lambda h: px4_mode_name(h[2]) == "OFFBOARD")
    link.stop_setpoints()
    if any(m != "AUTO.LOITER" for m in out["mode_next_heartbeats"]):
        out["back_to_loiter_acks"] = _acks(link.set_mode("AUTO.LOITER"))
    if armed:
        time.sleep(rng.uniform(0.0, 1.0))
        disarm = link.arm(False)
        out["disarm_acks"] = _acks(disarm)
        out["disarm_ack_to_disarmed_heartbeat_s"] = _lag_to_heartbeat(link, disarm, lambda h: not h[1] & 128)
        out["lifted_off"] = disarm.result != 0 or link.landed_state() != "ON_GROUND"
        if out["lifted_off"]:
            out["land_acks"] = _acks(link.land())
            out["landed_and_disarmed"] = link.wait_for(lambda: link.armed() is False, 25.0)
            link.set_mode("AUTO.LOITER")
    link.wait_for(lambda: link.mode() == "AUTO.LOITER" and not link.armed(), 2.5)
    out["final"] = {"mode": link.mode(), "armed": link.armed(), "landed_state": link.landed_state()}
    return out


def run_pymavlink(log_dir: Path, sitl: Path, series_path: Path | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with Px4Sih(sitl, log_dir=log_dir) as px4, Px4ApiLink() as link:
        out["ready_after_s"] = round(px4.ready_after_s or math.nan, 2)
        if not link.wait_for(lambda: bool(link.rec.heartbeats) and bool(link.rec.local_position), 10.0):
            raise RuntimeError("no HEARTBEAT / LOCAL_POSITION_NED on the API link within 10 s")
        out["boot_mode"] = link.mode()
        out["boot_base_mode"] = link.rec.heartbeats[-1][1]
        out["boot_system_status"] = link.rec.heartbeats[-1][3]
        t_idle0 = time.monotonic()
        time.sleep(10.0)
        t_idle1 = time.monotonic()
        lp_idle = np.array([p for p in link.rec.local_position if t_idle0 <= p[0] < t_idle1], float)
        # offboard entry rule (disarmed, on the ground)
        rng = np.random.default_rng(0)
        trials = [_offboard_trial(link, rng, n, 0.0, armed=False) for n in (0, 1, 2, 5)]
        trials += [_offboard_trial(link, rng, 1, w, armed=False) for w in (0.5, 1.5)]
        trials += [_offboard_trial(link, rng, n, 0.0, armed=True) for n in (0, 1, 2, 5)]
        trials += [_offboard_trial(link, rng, 1, w, armed=True) for w in (0.5, 1.5)]
        trials += [_offboard_trial(link, rng, 0, 0.0, armed=True, settle_s=0.0)]  # right after the arm ACK
        out["offboard_entry"] = trials
        # the MAVSDK example's sequence: arm, one setpoint, OFFBOARD at once, 20 Hz stream
        time.sleep(1.2 + rng.uniform(0.0, 1.0))
        arm = link.arm()
        t_arm = arm.t_ack if arm.t_ack is not None else time.monotonic()
        out["arm"] = {"acks": _acks(arm), "ack_latency_s": [round(t - arm.t_send, 4) for t in arm.times],
                      "armed_heartbeat_lag_after_ack_s": _lag_to_heartbeat(link, arm, lambda h: h[1] & 128)}
        pos = link.local_position_ned() or (0.0, 0.0, 0.0)
        link.set_position_ned(pos[0], pos[1], pos[2], 0.0)
        mode = link.set_mode("OFFBOARD")
        flight: dict[str, Any] = {"offboard_acks_example_pattern": _acks(mode),
                                  "offboard_ack_latency_s": [round(t - mode.t_send, 4) for t in mode.times],
                                  "setpoints_before_mode_command": 1}
        if mode.result != 0:  # still fly, after a 1 s stream, to measure the rest
            time.sleep(1.0)
            flight["offboard_acks_after_1s_stream"] = _acks(link.set_mode("OFFBOARD"))
        t_fly0 = time.monotonic()
        link.set_position_ned(pos[0], pos[1], pos[2] - CLIMB_M, 0.0)
        time.sleep(6.0)
        link.set_position_ned(pos[0] + 1.0, pos[1], pos[2] - CLIMB_M, 90.0)
        time.sleep(6.0)
        flight["mode_in_flight"] = link.mode()
        # offboard loss in the air: the stream stops for 3 s (COM_OF_LOSS_T 1 s), then OFFBOARD again
        t_loss = time.monotonic()
        link.stop_setpoints()
        time.sleep(3.0)
        names = px4_stats.event_names(sitl)
        flight["offboard_loss"] = {
            "heartbeats_after_stream_stop": [{"t_s": round(h[0] - t_loss, 2), "mode": px4_mode_name(h[2]),
                                              "system_status": h[3]} for h in link.rec.heartbeats if h[0] > t_loss],
            "statustext": [{"t_s": round(t - t_loss, 2), "text": x} for t, _, x in link.rec.statustext if t > t_loss],
            "events": [{"t_s": round(e.t_mono - t_loss, 2), "id": f"0x{e.id:08x}", "name": names.get(e.id)}
                       for e in link.rec.events if e.t_mono > t_loss],
            "truth_height_drop_m": None}
        link.set_position_ned(pos[0] + 1.0, pos[1], pos[2] - CLIMB_M, 90.0)
        flight["offboard_loss"]["reentry_acks"] = _acks(link.set_mode("OFFBOARD"))
        time.sleep(2.0)
        flight["offboard_loss"]["mode_after_reentry"] = link.mode()
        t_land = time.monotonic()
        flight["land_acks"] = _acks(link.land())
        link.stop_setpoints()
        flight["disarmed_after_land"] = link.wait_for(lambda: link.armed() is False, 25.0)
        t_disarm = time.monotonic()
        flight["disarm_after_land_cmd_s"] = round(t_disarm - t_land, 2)
        time.sleep(3.0)
        t_end = time.monotonic()
        hb_after = [h for h in link.rec.heartbeats if h[0] > t_disarm]
        flight["heartbeat_after_disarm"] = [{"t_after_disarm_s": round(h[0] - t_disarm, 2), "base_mode": h[1],
                                             "custom_mode": h[2], "mode": px4_mode_name(h[2]),
                                             "system_status": h[3]} for h in hb_after]
        flight["landed_state_sequence"] = [{"t_after_arm_s": round(t - t_arm, 2), "state": LANDED_STATE.get(s, s)}
                                           for t, s in link.rec.landed if t >= t_arm - 0.5]
        out["flight"] = flight
        out["rates_idle_hz"] = px4_stats.rates(link.rec.times, t_idle0, t_idle1)
        out["rates_flight_hz"] = px4_stats.rates(link.rec.times, t_fly0, t_land)
        out["heartbeat_interval_idle_s"] = px4_stats.hb_intervals(link.rec.heartbeats, t_idle0, t_arm)
        out["heartbeat_interval_flight_s"] = px4_stats.hb_intervals(link.rec.heartbeats, t_arm, t_disarm)
        out["heartbeat_interval_all_s"] = px4_stats.hb_intervals(link.rec.heartbeats, 0.0, t_end)
        out["odometry"] = px4_stats.analyse_odometry(link.rec.odometry, link.rec.local_position, t_fly0, t_land)
        seen: dict[tuple[str, int, int], int] = {}
        for h in link.rec.heartbeats:
            key = (px4_mode_name(h[2]), h[1], h[3])
            seen[key] = seen.get(key, 0) + 1
        out["heartbeat_kinds"] = [{"mode": k[0], "base_mode": k[1], "armed": bool(k[1] & 128), "system_status": k[2],
                                   "count": c} for k, c in seen.items()]
        names = px4_stats.event_names(sitl)
        out["events"] = [e.as_dict() | {"t_after_arm_s": round(e.t_mono - t_arm, 2), "name": names.get(e.id)}
                         for e in link.rec.events]
        ids = [e.id for e in link.rec.events]
        out["event_counts"] = {f"0x{i:08x}": {"count": ids.count(i), "name": names.get(i)} for i in sorted(set(ids))}
        out["statustext"] = [{"t_after_arm_s": round(t - t_arm, 2), "severity": s, "text": x}
                             for t, s, x in link.rec.statustext]
        lp_all = np.array(link.rec.local_position, float)
    truth = px4.truth_arrays()
    out["truth_rate_hz"] = round((len(truth["t"]) - 1) / max(truth["t"][-1] - truth["t"][0], 1e-6), 2)
    # local origin vs the true start (vehicle at rest, disarmed): LOCAL_POSITION_NED minus truth (0 at start)
    ned_idle, how, clock_off = px4_stats.align_truth(truth, lp_idle)
    offset = lp_idle[:, 2:5].mean(axis=0) - ned_idle.mean(axis=0)
    out["local_origin_offset_vs_true_start_ned_m"] = [round(float(v), 3) for v in offset]
    out["local_origin_offset_horizontal_m"] = round(float(np.hypot(offset[0], offset[1])), 3)
    # estimate error in flight (landed state IN_AIR), raw and with the pre-flight offset removed
    ned, how, clock_off = px4_stats.align_truth(truth, lp_all)
    ls = link.rec.landed
    t_air0 = next((t for t, s in ls if s == 2), t_fly0)
    t_air1 = next((t for t, s in ls if t > t_air0 and s in (1, 4)), t_land)
    sel = (lp_all[:, 0] >= t_air0) & (lp_all[:, 0] < t_air1)
    err = lp_all[sel, 2:5] - ned[sel]
    err0 = err - offset
    axes = ("north", "east", "down")
    out["estimate_error_in_flight_m"] = {
        "alignment": how, "clock_offset_lpn_minus_truth_s": clock_off,
        "window_s": round(float(t_air1 - t_air0), 2),
        "raw": {a: px4_stats.err_stats(err[:, i]) for i, a in enumerate(axes)} | {
            "horizontal": px4_stats.err_stats(np.hypot(err[:, 0], err[:, 1]))},
        "minus_preflight_offset": {a: px4_stats.err_stats(err0[:, i]) for i, a in enumerate(axes)} | {
            "horizontal": px4_stats.err_stats(np.hypot(err0[:, 0], err0[:, 1]))},
        "height_error_up_m": px4_stats.err_stats(-err[:, 2]),
        "dynamics_in_flight": px4_stats.error_dynamics(lp_all[sel, 0], err),
    }
    # at rest before the trials (disarmed, on the ground): the estimate's wander and its error's dynamics
    err_idle = lp_idle[:, 2:5] - ned_idle
    out["estimate_at_rest_m"] = {"std": [round(float(v), 4) for v in lp_idle[:, 2:5].std(axis=0)],
                                 "peak_to_peak": [round(float(v), 4) for v in np.ptp(lp_idle[:, 2:5], axis=0)],
                                 "dynamics": px4_stats.error_dynamics(lp_idle[:, 0], err_idle)}
    if series_path is not None:
        series_path.parent.mkdir(parents=True, exist_ok=True)
        with open(series_path, "wb") as f:
            np.savez_compressed(f, t_s=lp_all[:, 0] - t_arm, est_ned_m=lp_all[:, 2:5], truth_ned_m=ned,
                                in_air=sel, preflight_offset_ned_m=offset)
    up = truth["pos_enu_m"][:, 2]
    out["truth_flight"] = {"max_height_m": round(float(up.max()), 3), "final_height_m": round(float(up[-1]), 3),
                           "est_max_height_m": round(float(-(lp_all[:, 4] - offset[2]).min()), 3)}
    tl = truth["t_mono"]
    loss = (tl >= t_loss) & (tl < t_loss + 3.0)
    if loss.any():
        z = truth["pos_enu_m"][loss, 2]
        out["flight"]["offboard_loss"]["truth_height_drop_m"] = round(float(z[0] - z.min()), 3)
    out["ulogs"] = [p.name for p in px4.ulogs]
    return out


# ---------------------------------------------------------------------- run B: MAVSDK 4.x
async def _mavsdk_example(result: dict[str, Any]) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import OffboardError, PositionNedYaw

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mav:
        await mav.add_any_connection("udpin://127.0.0.1:14540")
        system = await mav.first_autopilot(timeout_s=20.0)
        if system is None:
            result["error"] = "MAVSDK found no autopilot"
            return
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await act.arm()
        result["arm"] = "ok"
        await off.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
        try:
            await off.start()
            result["offboard_start"] = "accepted"
        except OffboardError as exc:
            result["offboard_start"] = f"OffboardError: {exc}"
            await act.disarm()
            return
        await off.set_position_ned(PositionNedYaw(0.0, 0.0, -CLIMB_M, 0.0))
        await asyncio.sleep(8.0)
        result["flight_mode_in_air"] = _name(await tel.flight_mode())
        pv = await tel.position_velocity_ned()
        result["estimate_height_end_of_hover_m"] = round(-float(pv.position.down_m), 3)
        result["t_end_of_hover_mono"] = time.monotonic()
        await act.land()
        end = asyncio.get_running_loop().time() + 25.0
        while await tel.armed() and asyncio.get_running_loop().time() < end:
            await asyncio.sleep(0.2)
        result["disarmed"] = not await tel.armed()
        result["landed_state"] = _name(await tel.landed_state())


def run_mavsdk(log_dir: Path, sitl: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"pattern": "MAVSDK-Python examples/offboard_position_ned.py: arm, "
                                      "set_position_ned(0,0,0,0), offboard.start() at once",
                           "mavsdk_version": _mavsdk_version()}
    with Px4Sih(sitl, log_dir=log_dir) as px4:
        try:
            asyncio.run(asyncio.wait_for(_mavsdk_example(out), timeout=60.0))
        except TimeoutError:
            out["error"] = "timed out after 60 s"
    truth = px4.truth_arrays()
    up = truth["pos_enu_m"][:, 2]
    out["truth_max_height_m"] = round(float(up.max()), 3)
    t_hover = out.pop("t_end_of_hover_mono", None)
    if t_hover is not None:
        out["truth_height_end_of_hover_m"] = round(float(np.interp(t_hover, truth["t_mono"], up)), 3)
    out["truth_final_height_m"] = round(float(up[-1]), 3)
    out["ulogs"] = [p.name for p in px4.ulogs]
    return out


def _name(v: Any) -> str:
    return str(getattr(v, "name", v))


def _mavsdk_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("mavsdk")
    except Exception:  # noqa: BLE001 - optional
        return None


# ---------------------------------------------------------------------- report
def _fmt(v: Any) -> str:
    return "-" if v is None else str(v)


def _trial_cell(t: dict[str, Any]) -> str:
    lifted = " [lifted off]" if t.get("lifted_off") else ""
    return f"{' then '.join(t['acks'])} ({', '.join(t['mode_next_heartbeats'])}){lifted}"


def markdown(doc: dict[str, Any]) -> str:
    m = doc["metadata"]
    lines = ["# Real PX4 SITL (SIH) behaviour, measured by tools/measure_px4.py", "",
             f"{m['timestamp_utc']}; flightstack {m['git_commit'][:10] if m['git_commit'] else '-'}; PX4 "
             f"{_fmt(m['px4_commit'])[:10]} ({_fmt(m['px4_describe'])}); {m['machine']['cpu_count']} x "
             f"{m['machine']['cpu_model']}; load average at start {m['loadavg_start']}.", ""]
    runs = doc["runs"]
    hdr = "| measure | " + " | ".join(f"run {i + 1}" for i in range(len(runs))) + " |"
    sep = "| --- |" + " --- |" * len(runs)

    def row(name: str, fn: Any) -> str:
        vals = []
        for r in runs:
            try:
                vals.append(_fmt(fn(r)))
            except (KeyError, IndexError, TypeError):
                vals.append("-")
        return f"| {name} | " + " | ".join(vals) + " |"

    a = lambda r: r["pymavlink"]  # noqa: E731
    lines += ["## Summary", "", hdr, sep,
              row("CPU busy / steal during the run", lambda r: f"{r['cpu']['busy']} / {r['cpu']['steal']}"),
              row("ready after (s)", lambda r: a(r)["ready_after_s"]),
              row("boot mode", lambda r: a(r)["boot_mode"]),
              row("API link total msgs/s idle", lambda r: a(r)["rates_idle_hz"]["_total"]),
              row("API link total msgs/s in flight", lambda r: a(r)["rates_flight_hz"]["_total"]),
              row("heartbeat interval idle median/p95/max (s)", lambda r: "{median}/{p95}/{max}".format(
                  **a(r)["heartbeat_interval_idle_s"])),
              row("heartbeat interval flight median/p95/max (s)", lambda r: "{median}/{p95}/{max}".format(
                  **a(r)["heartbeat_interval_flight_s"])),
              row("MAVSDK example (MAVSDK 4.x) offboard.start", lambda r: r["mavsdk"].get("offboard_start")),
              row("MAVSDK example: truth max / final height (m)",
                  lambda r: f"{r['mavsdk']['truth_max_height_m']} / {r['mavsdk']['truth_final_height_m']}"),
              row("MAVSDK example: estimate / truth height at the end of the 8 s hover (m)", lambda r: "{} / {}".format(
                  r["mavsdk"]["estimate_height_end_of_hover_m"], r["mavsdk"]["truth_height_end_of_hover_m"])),
              row("same sequence by pymavlink: OFFBOARD ACKs", lambda r: " then ".join(
                  a(r)["flight"]["offboard_acks_example_pattern"])),
              row("arm ACK -> armed heartbeat lag (s)", lambda r: a(r)["arm"]["armed_heartbeat_lag_after_ack_s"]),
              row("landed states after arm", lambda r: " > ".join(
                  f"{x['state']}@{x['t_after_arm_s']}" for x in a(r)["flight"]["landed_state_sequence"])),
              row("heartbeat mode after disarm", lambda r: ", ".join(sorted({
                  f"{h['mode']} (base {h['base_mode']})" for h in a(r)["flight"]["heartbeat_after_disarm"]}))),
              row("heartbeat (mode, base_mode, system_status) seen", lambda r: "; ".join(
                  f"{h['mode']} {h['base_mode']} {h['system_status']}" for h in a(r)["heartbeat_kinds"])),
              row("offboard loss in the air: heartbeat modes over 3 s", lambda r: ", ".join(
                  f"{h['mode']}@{h['t_s']}" for h in a(r)["flight"]["offboard_loss"]["heartbeats_after_stream_stop"])),
              row("offboard loss: events", lambda r: "; ".join(
                  f"{e['t_s']} s {e['name'].split(':')[0] if e['name'] else e['id']}"
                  for e in a(r)["flight"]["offboard_loss"]["events"])),
              row("offboard loss: OFFBOARD again (ACKs), mode 2 s later", lambda r: "{} -> {}".format(
                  " then ".join(a(r)["flight"]["offboard_loss"]["reentry_acks"]),
                  a(r)["flight"]["offboard_loss"]["mode_after_reentry"])),
              row("ODOMETRY frame_id / child_frame_id", lambda r: f"{a(r)['odometry']['frame_id']} / "
                                                                  f"{a(r)['odometry']['child_frame_id']}"),
              row("ODOMETRY velocity frame (rms vs NED / vs body)", lambda r: "{} ({} / {})".format(
                  a(r)["odometry"]["velocity_frame"], a(r)["odometry"]["vel_rms_diff_vs_local_position_ned_mps"],
                  a(r)["odometry"]["vel_rms_diff_vs_body_frd_mps"])),
              row("local origin - true start, NED (m)", lambda r: a(r)["local_origin_offset_vs_true_start_ned_m"]),
              row("truth max height / estimate max height (m)", lambda r: f"{a(r)['truth_flight']['max_height_m']} / "
                                                                          f"{a(r)['truth_flight']['est_max_height_m']}"),
              row("EVENT messages (count, distinct ids)", lambda r: f"{len(a(r)['events'])}, "
                                                                    f"{len({e['id'] for e in a(r)['events']})}"),
              "", "## Estimate error in flight (LOCAL_POSITION_NED - SIH truth, m)", "",
              "Aligned by reception time (SIH's HIL_STATE_QUATERNION carries time_usec 0 in this build). "
              "`minus_preflight_offset`: the error less the local-origin offset measured at rest before arming. "
              "Series: `estimate_vs_truth_run<N>.npz`.", "", hdr, sep]
    for kind in ("raw", "minus_preflight_offset"):
        for ax in ("north", "east", "down", "horizontal"):
            lines.append(row(f"{kind} {ax}: mean / p95 abs / max abs", lambda r, k=kind, x=ax: "{mean} / {p95_abs} / "
                             "{max_abs}".format(**a(r)["estimate_error_in_flight_m"][k][x])))
    for ax in ("north", "east", "down"):
        lines.append(row(f"{ax}: 1 s increment std (m) / autocorrelation 1/e time (s), in flight",
                         lambda r, x=ax: "{increment_std_1s_m} / {autocorr_1e_s}".format(
                             **a(r)["estimate_error_in_flight_m"]["dynamics_in_flight"][x])))
        lines.append(row(f"{ax}: 1 s increment std (m) / autocorrelation 1/e time (s), at rest",
                         lambda r, x=ax: "{increment_std_1s_m} / {autocorr_1e_s}".format(
                             **a(r)["estimate_at_rest_m"]["dynamics"][x])))
    lines.append(row("estimate at rest: peak-to-peak N/E/D over 10 s (m)", lambda r: a(r)["estimate_at_rest_m"][
        "peak_to_peak"]))
    lines += ["", "## OFFBOARD entry on the ground: setpoints (20 Hz) right before DO_SET_MODE", "",
              "The COMMAND_ACKs in arrival order, then the mode in the next two heartbeats (armed: the 20 Hz stream "
              "goes on after the command when there was one before it).", "", hdr, sep]
    for i, t in enumerate(runs[0]["pymavlink"]["offboard_entry"]):
        when = "disarmed" if not t["armed"] else f"armed {t['settle_after_arm_s']} s ago"
        lines.append(row(f"{when}: {t['setpoints_before']} setpoint(s), then "
                         f"{t['wait_after_last_setpoint_s']} s", lambda r, i=i: _trial_cell(a(r)["offboard_entry"][i])))
    lines.append(row("arm ACK -> armed heartbeat, all samples (s)", lambda r: sorted(
        [x["arm_ack_to_armed_heartbeat_s"] for x in a(r)["offboard_entry"] if x.get("arm_ack_to_armed_heartbeat_s")]
        + [a(r)["arm"]["armed_heartbeat_lag_after_ack_s"]])))
    lines.append(row("disarm ACK -> disarmed heartbeat (s)", lambda r: sorted(
        x["disarm_ack_to_disarmed_heartbeat_s"] for x in a(r)["offboard_entry"]
        if x.get("disarm_ack_to_disarmed_heartbeat_s") is not None)))
    lines += ["", "## Message rates on the API link (Hz, run 1)", "", "| message | idle | flight |",
              "| --- | --- | --- |"]
    r1 = runs[0]["pymavlink"]
    for k in r1["rates_idle_hz"]:
        lines.append(f"| {k} | {r1['rates_idle_hz'][k]} | {r1['rates_flight_hz'].get(k, '-')} |")
    lines += ["", "## EVENT messages (run 1; raw ids and arguments; names from the build's all_events.json)", "",
              "| t after arm (s) | id | name | args (hex) |", "| --- | --- | --- | --- |"]
    lines += [f"| {e['t_after_arm_s']} | {e['id_hex']} | {e.get('name', '-')} | {e['arguments_hex'] or '-'} |"
              for e in r1["events"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1, help="repetitions (each about 1.5-2 min)")
    ap.add_argument("--out", type=Path, default=ROOT / "tools/results/px4_sitl")
    ap.add_argument("--logs", type=Path, default=Path("/tmp/measure_px4"), help="PX4 logs, truth, .ulg")
    ap.add_argument("--no-mavsdk", action="store_true", help="skip run B (MAVSDK 4.x)")
    ap.add_argument("--md-only", action="store_true", help="rewrite behaviour.md from --out's behaviour.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.md_only:
        (args.out / "behaviour.md").write_text(markdown(json.loads((args.out / "behaviour.json").read_text())))
        return 0
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind: Px4Sih stops PX4 on the way out
    sitl = px4_sitl_dir()
    doc: dict[str, Any] = {"schema": "flightstack.px4_behaviour/1", "metadata": metadata(sitl), "runs": []}
    for i in range(args.runs):
        c0, t0 = _cpu_times(), time.monotonic()
        series = args.out / f"estimate_vs_truth_run{i + 1}.npz"
        run: dict[str, Any] = {"pymavlink": run_pymavlink(args.logs / f"run{i + 1}_pymavlink", sitl, series)}
        run["estimate_series"] = series.name
        if not args.no_mavsdk:
            run["mavsdk"] = run_mavsdk(args.logs / f"run{i + 1}_mavsdk", sitl)
        run["cpu"] = _cpu_share(c0, _cpu_times())
        run["duration_s"] = round(time.monotonic() - t0, 1)
        run["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
        doc["runs"].append(run)
        log.info("run %d done in %.0f s", i + 1, run["duration_s"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "behaviour.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    (args.out / "behaviour.md").write_text(markdown(doc))
    log.info("wrote %s and behaviour.md", args.out / "behaviour.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())

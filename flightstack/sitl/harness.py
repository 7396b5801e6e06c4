"""`flightstack sitl`: a full simulated flight with every part in its own process, talking over loopback.

Processes: the mock PX4 autopilot (``flightstack sim-autopilot``, real MAVLink 2 over UDP, rotorpy plant in
real time, publishing the plant's true state on ``flightstack/<vehicle>/sim/truth``), the simulated perception
(``flightstack perception``: at 10 Hz, the obstacles inside the scenario's 20 x 20 x 6 m sensing box around the
vehicle's TRUE pose, on ``flightstack/<vehicle>/obstacles``) and the onboard process (``flightstack run
--config``, exactly what runs on the Jetson; its planner gets obstacles only over Zenoh). The vehicle is
``uav1`` unless ``--vehicle`` says otherwise.

Zenoh: this process holds the session that others join, a router listening on ``tcp/127.0.0.1:7447``
(``--zenoh-port``; 0 picks a free port). Every child connects to it, so an outside tool connecting there in
client mode (e.g. ``mode = client``, ``connect = tcp/127.0.0.1:7447``) sees and can publish everything. With
gossip scouting off a router does not forward between two peers, so the children that exchange data also link
directly: perception listens on a second free loopback port that the autopilot (truth -> perception) and the
onboard (obstacles -> onboard) connect to.

This process only orchestrates them (and, with ``--fault``, relays the MAVLink traffic to inject link faults),
counts what crosses the bus, then judges the flight from the autopilot's ground truth: collision by the exact
scale test on the flown poses, goal reached, navigation time, cost, the 10 Hz loop's deadline misses, the
largest setpoint gap measured at the autopilot, solve-time statistics.

Exit code 0 only on success (goal reached, landed, no collision), 1 on a failed flight, 2 on bad arguments.
``--save DIR`` writes ``flight.json``, ``trajectory.npz`` (the autopilot's ground truth) and ``world.json``
like ``flightstack fly --save``, plus the processes' logs, the onboard and perception summaries and the .rrd
recording.

Faults (``--fault KIND@T[:ARG]``, T in seconds after tracking starts; repeatable):
``link-loss@T:D`` (no traffic either way for D s), ``setpoint-loss@T:D`` (onboard -> autopilot dropped),
``telemetry-freeze@T:D`` (autopilot -> onboard dropped except HEARTBEAT/COMMAND_ACK), ``telemetry-stale@T:D``
(telemetry keeps arriving but every message is a replay of the last one before T), ``obstacle-loss@T:D``
(the perception process is stopped with SIGSTOP for D s, so the onboard's obstacle data goes stale),
``pilot-mode@T:MODE`` (a ground station switches the autopilot to MODE, e.g. POSCTL), ``sigterm@T``
(SIGTERM to the onboard process), ``restart@T`` (SIGKILL the onboard process, i.e. a crash, and start it
again while the vehicle flies; the times of faults listed after it count from the restarted process's return to
tracking).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

EXIT_SUCCESS, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
FAULT_KINDS = ("link-loss", "setpoint-loss", "telemetry-freeze", "telemetry-stale", "obstacle-loss", "pilot-mode",
               "sigterm", "restart")
PASS_DURING_FREEZE = {0, 77, 253}  # HEARTBEAT, COMMAND_ACK, STATUSTEXT
TRACK_PATTERN = re.compile(r"-> TRACK")
PILOT_WAIT_PATTERN = re.compile(r"waiting for the pilot to select OFFBOARD")
DEFAULT_VEHICLE = "uav1"
DEFAULT_ZENOH_PORT = 7447
PERCEPTION_RATE_HZ = 10.0
TRUTH_RATE_HZ = 20.0  # the autopilot's truth feed: perception reads the latest pose at 10 Hz; less load than 50
SITL_BUDGET_S = 0.06  # scale_admm compute budget per plan in SITL (its default 0.08 s leaves the loop no slack)


# ---------------------------------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="wall", help="world to fly (sim.world: paper, wall, gap, corridor)")
    parser.add_argument("--seed", type=int, default=None, help="scenario seed (default 0)")
    parser.add_argument("--seeds", default=None, metavar="A-B[,C,...]",
                        help="a batch: one flight per seed (e.g. 0-49 or 1,4,9-12), one after another, into --save "
                        "DIR (flightstack.commands.sitl_batch: batch.jsonl, batch_summary.json, batch.md)")
    parser.add_argument("--resume", action="store_true", help="with --seeds: continue the batch in --save DIR "
                        "(fly only the seeds it has no record of)")
    parser.add_argument("--planner", default="scale_admm", help="planner name (flightstack.planners.registry)")
    parser.add_argument("--planner-option", action="append", default=[], metavar="KEY=VALUE",
                        help="planner option (VALUE parsed as JSON, else a string); repeatable. Default for "
                        f"scale_admm: budget_s={SITL_BUDGET_S} (room for the rest of the 100 ms loop)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="overrides",
                        help="onboard config override, e.g. failsafe.on_sigterm=handback (VALUE as JSON/string)")
    parser.add_argument("--headless", action="store_true", help="do not open a Rerun viewer on the recording")
    parser.add_argument("--save", default=None, metavar="DIR", help="write flight.json, trajectory.npz, world.json "
                        "(+ logs, onboard summary, flight.rrd) into DIR")
    parser.add_argument("--fault", action="append", default=[], metavar="KIND@T[:ARG]",
                        help=f"inject a fault T s after tracking starts; KIND in {', '.join(FAULT_KINDS)}")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="wall-clock limit for the whole flight (default: scenario limit + 60 s)")
    parser.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                        help="mock autopilot personality (sim-autopilot --personality) and the onboard link profile "
                        "(link.autopilot)")
    parser.add_argument("--autopilot-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for `flightstack sim-autopilot`, one token per use "
                        "(e.g. --autopilot-arg=--gust-std=0.5)")
    parser.add_argument("--perception-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for `flightstack perception`, one token per use "
                        "(e.g. --perception-arg=--dropout=0.2)")
    parser.add_argument("--vehicle", default=DEFAULT_VEHICLE,
                        help=f"vehicle name, keys flightstack/<vehicle>/... (default {DEFAULT_VEHICLE})")
    parser.add_argument("--zenoh-port", type=int, default=DEFAULT_ZENOH_PORT, metavar="PORT",
                        help="port of the Zenoh session others join, tcp/127.0.0.1:PORT (default "
                        f"{DEFAULT_ZENOH_PORT}; 0 = a free port)")
    parser.add_argument("--pilot-start", action="store_true", help="fly with mission.start = 'pilot' (the deployed "
                        "default): a ground station selects OFFBOARD and arms, as the pilot would")
    parser.add_argument("--nice", type=int, default=0, metavar="N",
                        help="run the SITL processes at this nice value (e.g. -5 on a busy machine; < 0 needs root): "
                        "on the vehicle the autopilot and the onboard computer do not share CPUs with other work")
    parser.add_argument("--fleet", default=None, metavar="NAME",
                        help="two-vehicle flight instead (flightstack.commands.sitl_fleet): 'crossing' = uav1 and uav2 "
                        "on routes that cross at the same time, each avoiding the other's published plan "
                        "(--set fleet.avoid_vehicles=false to fly blind to each other)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--result-json", default=None, metavar="FILE", help="write the full result as JSON")


@dataclass(frozen=True)
class Fault:
    kind: str
    t_s: float
    arg: str = ""

    @property
    def duration_s(self) -> float:
        return float(self.arg) if self.arg else 0.0


def parse_fault(text: str) -> Fault:
    """``KIND@T[:ARG]`` -> Fault (ValueError naming the problem)."""
    kind, at, rest = text.partition("@")
    if not at or kind not in FAULT_KINDS:
        raise ValueError(f"--fault {text!r}: expected KIND@T[:ARG] with KIND in {', '.join(FAULT_KINDS)}")
    t_s, _, arg = rest.partition(":")
    try:
        t = float(t_s)
    except ValueError:
        raise ValueError(f"--fault {text!r}: T {t_s!r} is not a number") from None
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"--fault {text!r}: T must be >= 0")
    if kind in ("link-loss", "setpoint-loss", "telemetry-freeze", "telemetry-stale", "obstacle-loss"):
        try:
            d = float(arg)
        except ValueError:
            raise ValueError(f"--fault {text!r}: {kind} needs a duration, e.g. {kind}@5:2") from None
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"--fault {text!r}: duration must be > 0")
    if kind == "pilot-mode":
        from flightstack.link.profiles import FlightMode

        try:
            FlightMode[arg.upper()]
        except KeyError:
            raise ValueError(f"--fault {text!r}: mode {arg!r} unknown (e.g. POSCTL, HOLD, LAND)") from None
    return Fault(kind, t, arg)


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _kv(items: list[str], what: str) -> dict[str, Any]:
    out = {}
    for item in items:
        key, eq, val = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{what} {item!r}: expected KEY=VALUE")
        value = _parse_value(val)
        if _has_null(value):
            raise ValueError(f"{what} {item!r}: null is not allowed (the onboard config is TOML, which has no null); "
                             "give a value, e.g. reference_lead_s=1e9 for the time-indexed reference")
        out[key.strip()] = value
    return out


def _has_null(value: Any) -> bool:
    if value is None:
        return True
    if isinstance(value, list):
        return any(_has_null(v) for v in value)
    if isinstance(value, dict):
        return any(_has_null(v) for v in value.values())
    return False


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---------------------------------------------------------------------------------------------- relay
def mavlink_msgid(datagram: bytes) -> int | None:
    """Message id of the first MAVLink packet in a datagram (v2 0xFD or v1 0xFE), None if not MAVLink."""
    if len(datagram) >= 10 and datagram[0] == 0xFD:
        return datagram[7] | (datagram[8] << 8) | (datagram[9] << 16)
    if len(datagram) >= 6 and datagram[0] == 0xFE:
        return datagram[5]
    return None


class MavlinkRelay:
    """UDP relay between the onboard process and the autopilot that can drop traffic on command.

    The autopilot sends to ``autopilot_side_port`` (its --send-port); the relay forwards to the onboard's
    ``onboard_port`` from its own ``onboard_side`` socket, and what the onboard sends back goes to the
    autopilot's listen port. Modes per direction: pass, drop, "freeze" (drop all but HEARTBEAT,
    COMMAND_ACK, STATUSTEXT) or "stale" (autopilot -> onboard: each message type is replaced by its last copy
    from before the mode was set, bytes and all: old values, old timestamps).
    """

    def __init__(self, autopilot_port: int, onboard_port: int) -> None:
        self.autopilot_addr = ("127.0.0.1", autopilot_port)
        self.onboard_addr = ("127.0.0.1", onboard_port)
        self.a_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a_sock.bind(("127.0.0.1", 0))
        self.o_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.o_sock.bind(("127.0.0.1", 0))
        self.autopilot_side_port = int(self.a_sock.getsockname()[1])
        self.down = "pass"  # autopilot -> onboard
        self.up = "pass"  # onboard -> autopilot
        self.counts = {"down": 0, "down_dropped": 0, "up": 0, "up_dropped": 0, "down_replayed": 0}
        self._last_down: dict[int, bytes] = {}
        self._stale: dict[int, bytes] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-relay", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.a_sock.close()
        self.o_sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.a_sock, self.o_sock], [], [], 0.05)
            except (OSError, ValueError):
                return
            for s in ready:
                try:
                    data, _addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.a_sock:
                    mode, key, dest, out = self.down, "down", self.onboard_addr, self.o_sock
                else:
                    mode, key, dest, out = self.up, "up", self.autopilot_addr, self.a_sock
                if mode == "drop" or (mode == "freeze" and mavlink_msgid(data) not in PASS_DURING_FREEZE):
                    self.counts[key + "_dropped"] += 1
                    continue
                if key == "down":
                    mid = mavlink_msgid(data)
                    if mode == "stale" and mid is not None and mid not in PASS_DURING_FREEZE:
                        if self._stale is None:
                            self._stale = dict(self._last_down)
                        if mid in self._stale:
                            data = self._stale[mid]
                            self.counts["down_replayed"] += 1
                    elif mode != "stale":
                        self._stale = None
                        if mid is not None:
                            self._last_down[mid] = data
                self.counts[key] += 1
                with contextlib.suppress(OSError):
                    out.sendto(data, dest)


def send_pilot_command(autopilot_port: int, command: int, params: tuple[float, ...]) -> None:
    """A ground station (system 255, as the pilot) sends COMMAND_LONG ``command`` to the autopilot (3 copies)."""
    from flightstack.link.connection import mavlink_dialect

    mav_mod = mavlink_dialect()
    mav = mav_mod.MAVLink(None, srcSystem=255, srcComponent=190)
    p = list(params) + [0.0] * (7 - len(params))
    data = mav_mod.MAVLink_command_long_message(1, 1, command, 0, *p).pack(mav)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(3):
            s.sendto(data, ("127.0.0.1", autopilot_port))
            time.sleep(0.05)


def send_pilot_mode(autopilot_port: int, mode_name: str, autopilot: str = "px4") -> None:
    """A ground station (system 255) asks the autopilot for ``mode_name`` with MAV_CMD_DO_SET_MODE, encoded for
    ``autopilot`` ("px4": main/sub mode, "ardupilot": copter mode number)."""
    from flightstack.link.profiles import FlightMode, profile_for

    cmd = profile_for(autopilot).set_mode_command(FlightMode[mode_name.upper()])
    send_pilot_command(autopilot_port, cmd.command, cmd.params)


# ---------------------------------------------------------------------------------------------- bus hub
class BusHub:
    """The Zenoh session that others join: a router listening on ``endpoint`` (``tcp/127.0.0.1:PORT``).

    Every SITL process connects to it; an outside tool connects to it in client mode (a Zenoh router
    forwards between its peers and its clients; with gossip scouting off, not between two peers, which is
    why the SITL processes that exchange data also link to each other directly). Meanwhile it counts what
    crosses the bus: obstacle snapshots (from perception), the plant's truth feed (from the autopilot), the
    onboard's state / plan / status and the onboard phases in order.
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

    def close(self) -> None:
        for part in (self.obstacles, self.truth, self.fleet):
            with contextlib.suppress(Exception):
                part.close()
        self.session.close()


# ---------------------------------------------------------------------------------------------- processes
class Child:
    """A child process with its combined output teed to a log file and scanned for patterns."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log_path: Path,
                 watch: re.Pattern[str] | None = None, watch2: re.Pattern[str] | None = None,
                 nice: int = 0) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in wait()
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     bufsize=1, start_new_session=True)
        if nice:
            try:
                os.setpriority(os.PRIO_PROCESS, self.proc.pid, nice)
            except OSError as exc:  # not permitted (needs root / CAP_SYS_NICE for < 0): run at normal priority
                logger.warning("cannot set nice %d for %s: %s", nice, name, exc)
        self.watch = watch
        self.matched_at: float | None = None
        self.watch2 = watch2
        self.matched2_at: float | None = None
        self._reader = threading.Thread(target=self._read, name=f"log-{name}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log.write(line)
            self._log.flush()
            if self.watch is not None and self.matched_at is None and self.watch.search(line):
                self.matched_at = time.monotonic()
            if self.watch2 is not None and self.matched2_at is None and self.watch2.search(line):
                self.matched2_at = time.monotonic()

    def _signal_group(self, sig: int) -> None:
        """Signal the child's whole process group (it leads its own: ``start_new_session``), so that processes it
        started stop with it."""
        with contextlib.suppress(ProcessLookupError, PermissionError):  # the group is gone already
            os.killpg(self.proc.pid, sig)

    def terminate(self) -> None:
        if self.proc.poll() is None:
            self._signal_group(signal.SIGTERM)

    def wait(self, timeout_s: float) -> int:
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            logger.warning("%s did not exit within %.0f s: killing its process group", self.name, timeout_s)
            self._signal_group(signal.SIGKILL)
            rc = self.proc.wait(timeout=5.0)
        self._reader.join(2.0)
        self._log.close()
        return rc

    def tail(self, n: int = 15) -> str:
        try:
            return "".join(self.log_path.read_text(encoding="utf-8", errors="replace").splitlines(True)[-n:])
        except OSError:
            return ""


def child_env(home: Path) -> dict[str, str]:
    env = dict(os.environ)
    for key, sub in (("HOME", ""), ("XDG_CONFIG_HOME", ".config"), ("XDG_DATA_HOME", ".local/share"),
                     ("XDG_CACHE_HOME", ".cache")):
        p = home / sub if sub else home
        p.mkdir(parents=True, exist_ok=True)
        env[key] = str(p)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("NOTIFY_SOCKET", None)
    repo = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def write_checked_onboard_config(path: Path, sections: dict[str, dict[str, Any]], overrides: dict[str, Any],
                                 label: str = "") -> None:
    """Apply ``--set SECTION.KEY=VALUE`` overrides to ``sections``, validate them as an onboard config (relative
    paths against ``path``'s folder) and write the TOML file; a bad key or value is a ``ValueError`` naming it."""
    from flightstack.onboard.config import ConfigError, config_from_dict

    for key, val in overrides.items():
        sec, dot, name = key.partition(".")
        if not dot:
            raise ValueError(f"--set {key}: expected SECTION.KEY")
        sections.setdefault(sec, {})[name] = val
    try:
        config_from_dict(sections, base_dir=path.parent)
    except ConfigError as exc:
        raise ValueError(f"onboard config{f' ({label})' if label else ''}: {exc}") from None
    write_onboard_config(path, sections)


def _toml_value(v: Any) -> str:
    from flightstack.onboard.config import _toml_value as tv

    return tv(v)


def write_onboard_config(path: Path, sections: dict[str, dict[str, Any]]) -> None:
    lines = []
    for name, table in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")


# ---------------------------------------------------------------------------------------------- analysis
def _interp_rows(t_query: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_query, t, x[:, i]) for i in range(x.shape[1])], axis=1)


def cost_weights_of(planner_cfg: dict[str, Any] | None) -> dict[str, np.ndarray]:
    from sim.lockstep import DEFAULT_COST_WEIGHTS

    w = {k: np.asarray(v, float) for k, v in DEFAULT_COST_WEIGHTS.items()}
    for k in ("Q_s", "Q_u"):
        if planner_cfg and planner_cfg.get(k) is not None and len(planner_cfg[k]) == len(w[k]):
            w[k] = np.asarray(planner_cfg[k], float)
    return w


def navigation_cost(t_ap: np.ndarray, pos: np.ndarray, vel: np.ndarray, quat: np.ndarray, track_t0_ap: float,
                    t_end_mission: float, reference: Any, plan_records: list[dict[str, Any]],
                    weights: dict[str, np.ndarray]) -> tuple[float, float]:
    """The paper's navigation cost over 0.1 s control steps of mission time (sim.lockstep's definition),
    with the true state from the autopilot and the input the latest applied plan scheduled at each step."""
    from flightstack.onboard.loop import rpy_from_quat_wxyz
    from flightstack.planners.base import YAW

    tk = np.arange(0.0, max(t_end_mission, 0.0) + 1e-9, 0.1)
    ta = tk + track_t0_ap
    ok = ta <= t_ap[-1]
    tk, ta = tk[ok], ta[ok]
    if tk.size == 0:
        return 0.0, 0.0
    P, V, Q = _interp_rows(ta, t_ap, pos), _interp_rows(ta, t_ap, vel), _interp_rows(ta, t_ap, quat)
    applied = [(r["t_mission_s"], r["u0"]) for r in plan_records if r.get("applied") and r.get("u0")]
    ts_plan = np.array([a for a, _ in applied]) if applied else np.zeros(0)
    cs = cu = 0.0
    for i, t in enumerate(tk):
        s = np.concatenate([P[i], V[i], rpy_from_quat_wxyz(Q[i])])
        e = s - reference.window(float(t), 0.1, 1)[0]
        e[YAW] = math.remainder(float(e[YAW]), math.tau)
        cs += float(np.sum(weights["Q_s"] * e * e))
        j = int(np.searchsorted(ts_plan, t, side="right")) - 1
        u = np.asarray(applied[j][1], float) if j >= 0 else weights["u_hover"]
        du = u - weights["u_hover"]
        cu += float(np.sum(weights["Q_u"] * du * du))
    return cs, cu


def autopilot_t0_monotonic(ap_summary: dict[str, Any], ob_summary: dict[str, Any]) -> tuple[float | None, str]:
    """Monotonic time of the autopilot's t = 0 (both processes share CLOCK_MONOTONIC)."""
    for key in ("monotonic_start_s", "start_monotonic_s", "wall0_monotonic_s"):
        if isinstance(ap_summary.get(key), (int, float)):
            return float(ap_summary[key]), key
    if isinstance(ob_summary.get("autopilot_boot_monotonic_s"), (int, float)):
        return float(ob_summary["autopilot_boot_monotonic_s"]), "telemetry time_boot_ms"
    # estimate: our accepted arm command (onboard monotonic at the ACK) vs the autopilot's "armed" event
    armed = [e for e in ap_summary.get("events", []) if e.get("event") == "armed"]
    acks = [c for c in ob_summary.get("commands", []) if c["cmd"] == ["arm"] and c["result"] == "ACCEPTED"]
    if armed and acks:
        return float(acks[0]["t"]) - float(armed[0]["t_s"]), "arm-ack"
    return None, "unknown"


def analyse(work: Path, scenario: Any, ob_summary: dict[str, Any], ap_summary: dict[str, Any],
            traj: dict[str, np.ndarray]) -> dict[str, Any]:
    """Judge the flight from the autopilot's ground truth."""
    from flightstack.collision import first_collision
    from flightstack.geometry.robot import quadrotor_body
    from sim.lockstep import quat_wxyz_to_rotation

    t, pos, quat = traj["t"], traj["pos_enu"], traj["quat_wxyz"]
    vel = traj.get("vel_enu", np.zeros_like(pos))
    parts = quadrotor_body()
    collision = None
    if len(t):
        hit = first_collision(parts, list(scenario.obstacles), quat_wxyz_to_rotation(quat), pos)
        if hit is not None:
            collision = {"t_s": float(t[hit.k]), "step": int(hit.k), "part": int(hit.part),
                         "part_name": parts[hit.part].name, "obstacle": int(hit.obstacle),
                         "obstacle_name": scenario.obstacles[hit.obstacle].name, "alpha": float(hit.alpha),
                         "pos_enu_m": [float(v) for v in pos[hit.k]]}
    goal = np.asarray(scenario.goal_enu_m, float)
    dist = np.linalg.norm(pos - goal[None, :], axis=1) if len(t) else np.zeros(0)
    reached_idx = np.flatnonzero(dist <= scenario.goal_tolerance_m)
    t0_mono, t0_src = autopilot_t0_monotonic(ap_summary, ob_summary)
    track_mono = ob_summary.get("track_monotonic_t0_s")
    track_t0_ap = (track_mono - t0_mono) if (track_mono is not None and t0_mono is not None) else None
    nav_time = None
    if reached_idx.size and track_t0_ap is not None:
        nav_time = float(t[reached_idx[0]] - track_t0_ap)
    records = ob_summary.get("plan_records", [])
    weights = cost_weights_of(ob_summary.get("planner_config"))
    t_end = nav_time if nav_time is not None else (max((r["t_mission_s"] for r in records), default=0.0))
    cs = cu = math.nan
    if track_t0_ap is not None and len(t):
        cs, cu = navigation_cost(t, pos, vel, quat, track_t0_ap, t_end, scenario.reference, records, weights)
    final = ap_summary.get("final", {})
    loop = ob_summary.get("loop", {})
    landed = final.get("landed_state") == "ON_GROUND"
    reached = bool(reached_idx.size)
    success = (reached and collision is None and ob_summary.get("exit_code") == 0 and landed
               and "goal" in str(ob_summary.get("outcome", "")))
    solve = loop.get("solve_s", {})
    return {
        "success": bool(success),
        "collision": collision is not None,
        "collision_event": collision,
        "reached_goal": reached,
        "nav_time_s": nav_time,
        "final_goal_distance_m": float(dist[-1]) if dist.size else None,
        "cost": cs + cu, "cost_state": cs, "cost_input": cu,
        "cost_weights": {k: v.tolist() for k, v in weights.items()},
        "deadline_misses": loop.get("deadline_misses"),
        "loop_iterations": loop.get("iterations"),
        "deadline_miss_fraction": loop.get("deadline_miss_fraction"),
        "loop_jitter_s": loop.get("jitter_s"),
        "solve_time_s": solve,
        "max_setpoint_gap_s": ap_summary.get("setpoint_max_gap_offboard_s"),
        "max_setpoint_gap_any_s": ap_summary.get("setpoint_max_gap_s"),
        "onboard_streamer_max_gap_s": (ob_summary.get("streamer") or {}).get("max_gap_s"),
        "onboard_outcome": ob_summary.get("outcome"),
        "onboard_exit_code": ob_summary.get("exit_code"),
        "autopilot_final": final,
        "landed": landed,
        "track_start_autopilot_t_s": track_t0_ap,
        "clock_alignment": t0_src,
        "flight_time_s": float(t[-1]) if len(t) else 0.0,
    }


def save_flight_dir(out: Path, scenario: Any, planner_name: str, result: dict[str, Any], ob_summary: dict[str, Any],
                    traj: dict[str, np.ndarray], options: dict[str, Any]) -> None:
    """flight.json / trajectory.npz / world.json in the format of `flightstack fly --save` (sim.flight_io)."""
    from flightstack.geometry.robot import quadrotor_body
    from sim.flight_io import save_flight
    from sim.lockstep import CollisionEvent, FlightResult, PlanRecord

    records = ob_summary.get("plan_records", [])
    plans = [PlanRecord(index=i, t_start_s=float(r["t_mission_s"]), solve_time_s=float(r["solve_time_s"]),
                        latency_s=float(r["solve_time_s"]), t_apply_s=float(r["t_mission_s"] + r["solve_time_s"]),
                        status=str(r["status"]), applied=bool(r["applied"]),
                        overrun=bool(r["solve_time_s"] > 0.1), iterations=int(r.get("iterations", 0)),
                        min_alpha=float(r["min_alpha"]) if r.get("min_alpha") is not None else math.inf,
                        message=str(r.get("message", ""))) for i, r in enumerate(records)]
    ce = result.get("collision_event")
    collision = None if ce is None else CollisionEvent(
        step=ce["step"], t_s=ce["t_s"], part=ce["part"], part_name=ce["part_name"], obstacle=ce["obstacle"],
        obstacle_name=ce["obstacle_name"], alpha=ce["alpha"], pos_enu_m=tuple(ce["pos_enu_m"]))
    t, pos = traj["t"], traj["pos_enu"]
    K = len(t)
    outcome = "success" if result["success"] else ("collision" if collision else "timeout")
    loop = ob_summary.get("loop", {})
    fr = FlightResult(
        scenario=scenario.name, seed=scenario.seed, planner=planner_name, outcome=outcome,
        reached_goal=bool(result["reached_goal"]), nav_time_s=result["nav_time_s"], collision=collision,
        flight_time_s=float(t[-1]) if K else 0.0, cost=float(result["cost"]), cost_state=float(result["cost_state"]),
        cost_input=float(result["cost_input"]), cost_weights=result["cost_weights"],
        cost_weights_source="planner config" if ob_summary.get("planner_config") else "default",
        compute_scale=1.0, planner_period_s=float(loop.get("period_s", 0.1)), plant_rate_hz=200.0, plans=plans,
        deadline_overruns=int(loop.get("deadline_misses") or 0), skipped_ticks=int(loop.get("skipped_slots") or 0),
        planner_errors=int((ob_summary.get("plans") or {}).get("errors", 0)),
        rejected_plans=int((ob_summary.get("plans") or {}).get("rejected", 0)),
        final_pos_enu_m=pos[-1].copy() if K else np.zeros(3),
        final_goal_distance_m=float(result["final_goal_distance_m"] or 0.0), t_s=t, pos_enu_m=pos,
        quat_wxyz=traj["quat_wxyz"], vel_enu_mps=traj.get("vel_enu", np.zeros_like(pos)),
        setpoint_pos_enu_m=np.full((K, 3), np.nan), plan_index=np.full(K, -1, dtype=np.int64),
        obstacles=list(scenario.obstacles), robot_parts=quadrotor_body(), goal_enu_m=np.asarray(scenario.goal_enu_m),
        goal_tolerance_m=float(scenario.goal_tolerance_m), start_enu_m=np.asarray(scenario.start_enu_m),
        bounds_enu_m=np.asarray(scenario.bounds_enu_m), reference_t_s=np.asarray(scenario.reference.t_s),
        reference_pos_enu_m=np.asarray(scenario.reference.pos_enu_m), wall_time_s=float(options.get("wall_s", 0.0)),
        options={"sitl": True, "trajectory_time": "seconds since the mock autopilot started",
                 "track_start_autopilot_t_s": result["track_start_autopilot_t_s"],
                 "max_setpoint_gap_s": result["max_setpoint_gap_s"],
                 "deadline_miss_fraction": result["deadline_miss_fraction"], **options},
    )
    save_flight(fr, out)


def summary_text(scenario: Any, planner: str, r: dict[str, Any]) -> str:
    st = r.get("solve_time_s") or {}
    lines = [f"sitl {scenario.name} seed {scenario.seed} planner {planner}: {'SUCCESS' if r['success'] else 'FAILED'}"
             f" ({r['onboard_outcome']}, onboard exit {r['onboard_exit_code']})"]
    if r["collision_event"]:
        c = r["collision_event"]
        lines.append(f"  COLLISION at t = {c['t_s']:.2f} s: {c['part_name']} vs {c['obstacle_name']} "
                     f"(alpha* = {c['alpha']:.3f})")
    else:
        lines.append("  collision: none (exact scale test on the autopilot's ground truth)")
    nav = r["nav_time_s"]
    lines.append(f"  goal reached: {r['reached_goal']}" + (f" after {nav:.2f} s of tracking" if nav is not None else "")
                 + (f"; final distance {r['final_goal_distance_m']:.2f} m" if r["final_goal_distance_m"] is not None
                    else "") + f"; landed: {r['landed']}")
    lines.append(f"  flight time {r['flight_time_s']:.1f} s (autopilot clock; the whole run took "
                 f"{r.get('wall_s', 0.0):.1f} s)")
    lines.append(f"  cost {r['cost']:.1f} (state {r['cost_state']:.1f}, input {r['cost_input']:.1f})")
    it, miss = r.get("loop_iterations") or 0, r.get("deadline_misses") or 0
    lines.append(f"  10 Hz loop: {miss}/{it} deadline misses ({100.0 * miss / max(it, 1):.2f} %)")
    gap = r["max_setpoint_gap_s"]
    lines.append("  max setpoint gap at the autopilot (OFFBOARD): " + (f"{gap:.3f} s" if gap is not None else "n/a"))
    if st.get("n"):
        lines.append(f"  solve time: n {st['n']}, median {1e3 * st['median']:.1f} ms, p95 {1e3 * st['p95']:.1f} ms, "
                     f"max {1e3 * st['max']:.1f} ms")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- the flight
def run_sitl(scenario_name: str, seed: int, *, planner: str, planner_options: dict[str, Any],
             overrides: dict[str, Any], faults: list[Fault], work: Path, timeout_s: float | None,
             autopilot_args: list[str], pilot_start: bool = False, nice: int = 0,
             perception_args: list[str] | None = None, vehicle: str = DEFAULT_VEHICLE,
             zenoh_port: int = DEFAULT_ZENOH_PORT, autopilot: str = "px4") -> dict[str, Any]:
    """Fly one SITL mission in ``work``; returns the result dict (see :func:`analyse`) plus bookkeeping.

    ``zenoh_port``: the hub listens on ``tcp/127.0.0.1:<zenoh_port>`` (0 = a free port). ``result["bus_received"]``
    holds the hub's counts, ``result["perception"]`` the perception process's summary.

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
    personality = autopilot  # the name `autopilot` is the autopilot Child below
    if personality not in ("px4", "ardupilot"):
        raise ValueError(f"autopilot: {personality!r}, expected 'px4' or 'ardupilot'")
    if isinstance(zenoh_port, bool) or not isinstance(zenoh_port, int) or not 0 <= zenoh_port <= 65535:
        raise ValueError(f"--zenoh-port: got {zenoh_port!r}, expected a port 0..65535 (0 = a free port)")
    ap_port, ob_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port or free_port(socket.SOCK_STREAM)}"
    perception_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"  # the direct links (see the module doc)
    start = np.asarray(scenario.start_enu_m, float)
    sections: dict[str, dict[str, Any]] = {
        "vehicle": {"name": vehicle},
        "link": {"url": f"udpin://127.0.0.1:{ob_port}", "autopilot": personality},
        "mission": {"file": "mission.json", "start": "pilot" if pilot_start else "auto",
                    "takeoff_alt_m": float(max(start[2], 0.5)),
                    "goal_tolerance_m": float(scenario.goal_tolerance_m)},
        "planner": {"name": planner, "options": planner_options},
        "timing": {"preoffboard_s": 1.2},
        "obstacles": {"source": "zenoh", "connect": [endpoint, perception_ep], "listen": [], "publish": True},
        "record": {"rrd_path": "flight.rrd", "summary_path": "onboard_summary.json"},
        "systemd": {"notify": False},
    }
    write_checked_onboard_config(work / "onboard.toml", sections, overrides)
    env = child_env(work / "home")
    py = sys.executable
    link_faults = [f for f in faults if f.kind in ("link-loss", "setpoint-loss", "telemetry-freeze", "telemetry-stale")]
    relay = MavlinkRelay(ap_port, ob_port) if link_faults else None
    send_port = relay.autopilot_side_port if relay else ob_port
    if relay:
        relay.start()
    children: list[Child] = []
    ap_dir = work / "autopilot"
    ob_rc: int | None = None
    fault_log: list[dict[str, Any]] = []
    hub: BusHub | None = None
    perception_summary = work / "perception.json"
    try:
        hub = BusHub(endpoint, vehicle)
        perception = Child("perception", [py, "-m", "flightstack.cli", "perception", "--scenario", scenario_name,
                                          "--seed", str(seed), "--vehicle", vehicle, "--zenoh-connect", endpoint,
                                          "--zenoh-listen", perception_ep, "--pose-source", "truth",
                                          "--rate-hz", str(PERCEPTION_RATE_HZ), "--summary", str(perception_summary),
                                          *(perception_args or [])], env, work / "perception.log", nice=nice)
        children.append(perception)
        autopilot = Child("autopilot", [py, "-m", "flightstack.cli", "sim-autopilot", "--personality", personality,
                                        "--listen-port", str(ap_port),
                                        "--send-port", str(send_port), "--seed", str(seed), "--start",
                                        str(start[0]), str(start[1]), "0.0", "--save", str(ap_dir),
                                        "--zenoh-connect", endpoint, "--zenoh-connect", perception_ep,
                                        "--vehicle", vehicle, "--truth-rate", str(TRUTH_RATE_HZ),
                                        *autopilot_args], env, work / "autopilot.log", nice=nice)
        children.append(autopilot)
        onboard_cmd = [py, "-m", "flightstack.cli", "run", "--config", str(work / "onboard.toml")]
        onboard = Child("onboard", onboard_cmd, env, work / "onboard.log", watch=TRACK_PATTERN,
                        watch2=PILOT_WAIT_PATTERN, nice=nice)
        pilot_started = False
        children.append(onboard)
        n_restarts = 0
        limit = timeout_s if timeout_s is not None else scenario.time_limit_s + 60.0
        deadline = wall0 + limit
        # faults given after a restart count from the restarted process's own return to TRACK
        segments: list[list[Fault]] = [[]]
        for f in faults:
            segments[-1].append(f)
            if f.kind == "restart":
                segments.append([])
        pending = sorted(segments.pop(0), key=lambda f: f.t_s)
        track_t0: float | None = None
        resume_obstacles_at: float | None = None
        restore: list[tuple[float, str, str]] = []  # (time, direction, mode)
        while onboard.proc.poll() is None and time.monotonic() < deadline:
            if autopilot.proc.poll() is not None:
                logger.error("the mock autopilot exited early (rc %s)", autopilot.proc.returncode)
                break
            if perception.proc.poll() is not None:
                logger.error("the perception process exited early (rc %s)", perception.proc.returncode)
                break
            now = time.monotonic()
            if pilot_start and not pilot_started and onboard.matched2_at is not None:
                pilot_started = True  # the pilot selects OFFBOARD, then arms (what a person does with the RC)
                fault_log.append({"kind": "pilot-start", "arg": "OFFBOARD+arm", "t_after_track_s": None})
                send_pilot_mode(ap_port, "OFFBOARD", personality)
                time.sleep(0.3)
                send_pilot_command(ap_port, 400, (1.0,))
            if track_t0 is None and onboard.matched_at is not None:
                track_t0 = onboard.matched_at
            if track_t0 is not None:
                t_track = now - track_t0
                while pending and pending[0].t_s <= t_track:
                    f = pending.pop(0)
                    fault_log.append({"kind": f.kind, "arg": f.arg, "t_after_track_s": t_track})
                    logger.warning("fault %s %s at %.2f s after tracking started", f.kind, f.arg, t_track)
                    if f.kind == "sigterm":
                        onboard.terminate()
                    elif f.kind == "restart":
                        onboard.proc.kill()
                        onboard.wait(5.0)
                        n_restarts += 1
                        onboard = Child(f"onboard{n_restarts + 1}", onboard_cmd, env,
                                        work / f"onboard{n_restarts + 1}.log", watch=TRACK_PATTERN, nice=nice)
                        children.append(onboard)
                        pending = sorted(pending + (segments.pop(0) if segments else []), key=lambda f: f.t_s)
                        track_t0 = None
                        break
                    elif f.kind == "pilot-mode":
                        send_pilot_mode(ap_port, f.arg, personality)
                    elif f.kind == "obstacle-loss":
                        perception.proc.send_signal(signal.SIGSTOP)
                        resume_obstacles_at = now + f.duration_s
                    elif relay is not None:
                        dirs = {"link-loss": ("up", "down"), "setpoint-loss": ("up",),
                                "telemetry-freeze": ("down",), "telemetry-stale": ("down",)}[f.kind]
                        mode = {"telemetry-freeze": "freeze", "telemetry-stale": "stale"}.get(f.kind, "drop")
                        for d in dirs:
                            setattr(relay, d, mode)
                            restore.append((now + f.duration_s, d, "pass"))
            if resume_obstacles_at is not None and now >= resume_obstacles_at:
                perception.proc.send_signal(signal.SIGCONT)
                resume_obstacles_at = None
                fault_log.append({"kind": "restore", "arg": "perception", "t_after_track_s": now - (track_t0 or now)})
            for item in list(restore):
                if now >= item[0]:
                    setattr(relay, item[1], item[2])
                    restore.remove(item)
                    fault_log.append({"kind": "restore", "arg": item[1], "t_after_track_s": now - (track_t0 or now)})
            time.sleep(0.02)
        if onboard.proc.poll() is None:
            logger.warning("flight wall-clock limit (%.0f s) reached: stopping the onboard process", limit)
            onboard.terminate()
        ob_rc = onboard.wait(45.0)
        time.sleep(0.5)  # the autopilot records a little more ground truth after the onboard exits
    finally:
        for c in children:
            if c.name == "perception" and c.proc.poll() is None:
                c.proc.send_signal(signal.SIGCONT)
        bus_seen = stop_children(children, hub)
        if relay is not None:
            relay.stop()
    ob_summary: dict[str, Any] = {}
    ap_summary: dict[str, Any] = {}
    traj: dict[str, np.ndarray] = {"t": np.zeros(0), "pos_enu": np.zeros((0, 3)), "quat_wxyz": np.zeros((0, 4))}
    problems = []
    try:
        ob_summary = json.loads((work / "onboard_summary.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        problems.append(f"onboard summary missing ({exc}); onboard log tail:\n{onboard.tail()}")
    try:
        ap_summary = json.loads((ap_dir / "autopilot.json").read_text())
        with np.load(ap_dir / "trajectory.npz") as z:
            traj = {k: z[k] for k in z.files}
    except (OSError, json.JSONDecodeError, ValueError) as exc:
        problems.append(f"autopilot record missing ({exc}); autopilot log tail:\n{autopilot.tail()}")
    perception_out: dict[str, Any] = {}
    try:
        perception_out = json.loads(perception_summary.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        problems.append(f"perception summary missing ({exc}); perception log tail:\n{perception.tail()}")
    result = analyse(work, scenario, ob_summary, ap_summary, traj)
    result["bus_received"] = bus_seen
    result["perception"] = perception_out
    result["zenoh_endpoint"] = endpoint
    result.update({"scenario": scenario.name, "seed": seed, "planner": planner, "onboard_rc": ob_rc,
                   "faults": fault_log, "problems": problems, "wall_s": time.monotonic() - wall0,
                   "work_dir": str(work), "relay": relay.counts if relay else None,
                   "autopilot_events": ap_summary.get("events", []),
                   "setpoint_t": traj.get("setpoint_t", np.zeros(0)).tolist(),
                   "onboard_transitions": ob_summary.get("transitions", []),
                   "onboard_commands": ob_summary.get("commands", [])})
    if ob_rc not in (0, None) and ob_rc != ob_summary.get("exit_code"):
        result["problems"].append(f"onboard exit code {ob_rc}; log tail:\n{onboard.tail()}")
    result["_scenario_obj"] = scenario
    result["_ob_summary"] = ob_summary
    result["_traj"] = traj
    return result


def _open_viewer(rrd: Path) -> None:
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"  recording: {rrd} (no display; view it with `rerun {rrd}`)")
        return
    exe = shutil.which("rerun")
    if exe is None:
        print(f"  recording: {rrd} (`rerun` viewer not found on PATH)")
        return
    subprocess.Popen([exe, str(rrd)], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(f"  recording: {rrd} (opened in the Rerun viewer)")


def run(args: argparse.Namespace) -> int:
    try:
        faults = [parse_fault(f) for f in args.fault]
        planner_options = _kv(args.planner_option, "--planner-option")
        if args.planner in ("scale_admm", "proposed"):
            planner_options.setdefault("budget_s", SITL_BUDGET_S)
        overrides = _kv(args.overrides, "--set")
        from sim.world import list_scenarios

        if args.scenario not in list_scenarios():
            raise ValueError(f"--scenario {args.scenario!r}: expected one of {', '.join(list_scenarios())}")
        if args.seed is not None and args.seed < 0:
            raise ValueError(f"--seed: expected an integer >= 0, got {args.seed}")
        seeds = None
        if args.seeds is not None:
            from flightstack.commands.sitl_batch import parse_seeds

            seeds = parse_seeds(args.seeds)
            for bad, why in ((args.seed is not None, "--seed"), (not args.save, "no --save DIR"),
                             (args.fleet is not None, "--fleet")):
                if bad:
                    raise ValueError(f"--seeds: a batch needs --save DIR (its folder) and takes no --seed or "
                                     f"--fleet; got {why}")
        elif args.resume:
            raise ValueError("--resume: only with --seeds (a batch)")
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    seed = 0 if args.seed is None else args.seed

    def _interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)  # children are stopped by run_sitl's cleanup
    if args.fleet is not None:
        return _run_fleet(args, planner_options, overrides, seed)
    if seeds is not None:
        return _run_batch(args, seeds, planner_options, overrides, faults)
    work, tmp = _work_dir(args, "sitl")
    try:
        result = _fly_one(args, seed, work, planner_options, overrides, faults)
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    scenario = _save_result(Path(args.save) if args.save else None, args.planner, result, faults)
    saved = f"  saved: {args.save} (flight.json, trajectory.npz, world.json; logs in {work})" if args.save else ""
    _print_result(args, result, summary_text(scenario, args.planner, result), saved)
    if not args.headless and (work / "flight.rrd").exists():
        _open_viewer(work / "flight.rrd")
    return _finish(tmp, result["success"])


def _fly_one(args: argparse.Namespace, seed: int, work: Path, planner_options: dict[str, Any],
             overrides: dict[str, Any], faults: list[Fault]) -> dict[str, Any]:
    """One SITL flight of ``seed`` with the command line's options (:func:`run_sitl`)."""
    return run_sitl(args.scenario, seed, planner=args.planner, planner_options=planner_options,
                    overrides=overrides, faults=faults, work=work, timeout_s=args.timeout,
                    autopilot_args=list(args.autopilot_arg), pilot_start=args.pilot_start, nice=args.nice,
                    perception_args=list(args.perception_arg), vehicle=args.vehicle,
                    zenoh_port=args.zenoh_port, autopilot=args.autopilot)


def _save_result(out: Path | None, planner: str, result: dict[str, Any], faults: list[Fault]) -> Any:
    """Take the in-memory parts off ``result`` (they are not JSON), write the flight folder ``out`` (if given and
    the autopilot recorded a trajectory) and return the scenario."""
    scenario = result.pop("_scenario_obj")
    ob_summary = result.pop("_ob_summary")
    traj = result.pop("_traj")
    if out is not None and len(traj["t"]):
        save_flight_dir(out, scenario, planner, result, ob_summary, traj,
                        {"wall_s": result["wall_s"], "faults": [f.__dict__ for f in faults]})
    return scenario


def _work_dir(args: argparse.Namespace, name: str) -> tuple[Path, str | None]:
    """The run folder: ``--save DIR``/``name``, else a new temporary folder (returned too, to clean up)."""
    if args.save:
        return Path(args.save) / name, None
    tmp = tempfile.mkdtemp(prefix=f"flightstack-{name}-")
    return Path(tmp), tmp


def _print_result(args: argparse.Namespace, result: dict[str, Any], text: str, saved: str) -> None:
    """Write ``--result-json``; print the result as JSON (``--json``) or ``text``, its problems and ``saved``."""
    if args.result_json:
        Path(args.result_json).write_text(json.dumps(result, indent=1, default=_json_default))
    if args.json:
        print(json.dumps(result, default=_json_default))
        return
    print(text)
    for p in result["problems"]:
        print(f"  problem: {p}")
    if saved:
        print(saved)


def _finish(tmp: str | None, success: bool) -> int:
    """Remove the temporary run folder ``tmp`` after a success (else say where its logs are); the exit code."""
    if tmp is not None and success:
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp is not None:
        print(f"  logs kept in {tmp}")
    return EXIT_SUCCESS if success else EXIT_FAILURE


def stop_children(children: list[Child], hub: BusHub | None) -> dict[str, Any] | None:
    """Stop ``children`` in reverse start order (terminate all, then wait up to 20 s each) and close the Zenoh
    ``hub``; returns what the hub saw (None without one)."""
    for c in reversed(children):
        c.terminate()
    for c in reversed(children):
        c.wait(20.0)
    seen = hub.counts() if hub is not None else None
    if hub is not None:
        hub.close()
    return seen


def _run_batch(args: argparse.Namespace, seeds: list[int], planner_options: dict[str, Any],
               overrides: dict[str, Any], faults: list[Fault]) -> int:
    """``--seeds``: one flight per seed into ``--save DIR`` (flightstack.commands.sitl_batch)."""
    from flightstack.commands.sitl_batch import run_batch

    options = {"scenario": args.scenario, "planner": args.planner, "planner_options": planner_options,
               "overrides": overrides, "faults": [f.__dict__ for f in faults], "autopilot": args.autopilot,
               "autopilot_args": list(args.autopilot_arg), "perception_args": list(args.perception_arg),
               "pilot_start": bool(args.pilot_start), "seeds": seeds}

    def fly(seed: int, work: Path) -> dict[str, Any]:
        return _fly_one(args, seed, work, planner_options, overrides, faults)

    def save(flight_dir: Path, result: dict[str, Any]) -> None:
        _save_result(flight_dir, args.planner, result, faults)

    try:
        summary, interrupted = run_batch(Path(args.save), seeds, resume=args.resume, fly=fly, save=save,
                                         options=options, progress=print)
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    if args.result_json:
        Path(args.result_json).write_text(json.dumps(summary, indent=1, default=_json_default))
    if args.json:
        print(json.dumps(summary, default=_json_default))
    else:
        print((Path(args.save) / "batch.md").read_text())
    return EXIT_SUCCESS if (not interrupted and summary["flights"] == len(seeds)
                            and summary["successes"] == len(seeds)) else EXIT_FAILURE


def _run_fleet(args: argparse.Namespace, planner_options: dict[str, Any], overrides: dict[str, Any],
               seed: int) -> int:
    """``--fleet NAME``: the two-vehicle SITL (flightstack.commands.sitl_fleet)."""
    from flightstack.commands.sitl_fleet import fleet_summary_text, run_sitl_fleet

    avoid = bool(overrides.pop("fleet.avoid_vehicles", True))
    work, tmp = _work_dir(args, "sitl-fleet")
    try:
        result = run_sitl_fleet(args.fleet, work=work, planner=args.planner, planner_options=planner_options,
                                avoid_vehicles=avoid, overrides=overrides, timeout_s=args.timeout, nice=args.nice,
                                zenoh_port=args.zenoh_port, seed=seed)
    except ValueError as exc:
        sys.stderr.write(f"flightstack sitl: error: {exc}\n")
        return EXIT_USAGE
    _print_result(args, result, fleet_summary_text(result), "")
    return _finish(tmp, result["success"])


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


"""`flightstack doctor`: check what the onboard process needs, and say in plain words what is wrong.

Checks: the config file (and its mission file), torch and CUDA (versions, a small computation on the
configured device), the planner (constructible with the configured options), the MAVLink link (an autopilot
HEARTBEAT within the timeout, then position telemetry), the Zenoh session (opens on the configured
endpoints; with ``obstacles.source = "zenoh"``, whether obstacle snapshots arrive).
Exit code 0 when nothing failed, 1 otherwise (warnings do not fail).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_CONFIG = "/etc/flightstack/flightstack.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, metavar="FILE",
                        help=f"onboard config (default: {DEFAULT_CONFIG} if it exists, else the built-in defaults)")
    parser.add_argument("--link", default=None, metavar="URL", help="MAVLink URL to check instead of link.url")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="seconds to wait for a heartbeat / telemetry / obstacles (default 3)")
    parser.add_argument("--skip-link", action="store_true", help="do not check the MAVLink link")
    parser.add_argument("--skip-zenoh", action="store_true", help="do not check the Zenoh session")
    parser.add_argument("--skip-planner", action="store_true", help="do not construct the planner")


@dataclass
class Report:
    lines: list[tuple[str, str, str]] = field(default_factory=list)  # (status, check, text)

    def ok(self, check: str, text: str) -> None:
        self.lines.append(("ok", check, text))

    def warn(self, check: str, text: str) -> None:
        self.lines.append(("warn", check, text))

    def fail(self, check: str, text: str) -> None:
        self.lines.append(("FAIL", check, text))

    @property
    def failed(self) -> bool:
        return any(s == "FAIL" for s, _, _ in self.lines)

    def render(self) -> str:
        return "\n".join(f"{s:>4}  {c:<8} {t}" for s, c, t in self.lines)


def check_config(args: argparse.Namespace, rep: Report) -> Any:
    from flightstack.onboard.config import ConfigError, OnboardConfig, load_config
    from flightstack.onboard.mission import MissionError, load_mission

    path = args.config or (DEFAULT_CONFIG if Path(DEFAULT_CONFIG).exists() else None)
    if path is None:
        rep.warn("config", f"no --config given and {DEFAULT_CONFIG} does not exist: checking the built-in defaults")
        cfg = OnboardConfig()
    else:
        try:
            cfg = load_config(path)
        except ConfigError as exc:
            rep.fail("config", f"{path}: {exc}")
            return None
        rep.ok("config", f"{path} is valid (autopilot {cfg.link.autopilot}, link {cfg.link.url}, "
               f"planner {cfg.planner.name}, obstacles from {cfg.obstacles.source})")
    mpath = cfg.resolve_path(cfg.mission.file)
    try:
        m = load_mission(mpath)
        rep.ok("mission", f"{mpath}: {m.name!r}, {len(m.reference.t_s)} reference samples over "
               f"{m.reference.duration_s:.1f} s, {len(m.obstacles)} static obstacles")
    except MissionError as exc:
        (rep.fail if path is not None else rep.warn)("mission", str(exc))
    return cfg


def check_torch(cfg: Any, rep: Report) -> None:
    try:
        import torch
    except ImportError as exc:
        rep.fail("torch", f"torch is not installed ({exc}); on a Jetson install NVIDIA's JetPack wheel "
                 "(deploy/jetson/README.md)")
        return
    want = str((cfg.planner.options if cfg is not None else {}).get("device", "cpu"))
    cuda = torch.cuda.is_available()
    if cuda:
        rep.ok("torch", f"torch {torch.__version__}, CUDA {torch.version.cuda}: {torch.cuda.get_device_name(0)}")
    else:
        text = f"torch {torch.__version__}, no CUDA device"
        if want.startswith("cuda"):
            rep.fail("torch", text + f", but planner.options.device = {want!r}: install the JetPack torch wheel "
                     "(PyPI's aarch64 torch has no CUDA) or set device = 'cpu'")
            return
        rep.ok("torch", text + " (the planner runs on the CPU)")
    dev = want if (cuda or not want.startswith("cuda")) else "cpu"
    try:
        a = torch.randn(64, 64, dtype=torch.float64, device=dev)
        t0 = time.perf_counter()
        b = (a @ a.T).sum().item()
        if not math.isfinite(b):
            raise RuntimeError("non-finite result")
        rep.ok("torch", f"64x64 matmul on {dev}: {1e3 * (time.perf_counter() - t0):.2f} ms; "
               f"{torch.get_num_threads()} CPU threads")
    except Exception as exc:  # noqa: BLE001
        rep.fail("torch", f"a small computation on {dev} failed: {exc}")


def check_planner(cfg: Any, rep: Report) -> None:
    from flightstack.onboard.loop import make_planner_from_config

    try:
        t0 = time.perf_counter()
        p = make_planner_from_config(cfg.planner.name, dict(cfg.planner.options))
        rep.ok("planner", f"{getattr(p, 'name', cfg.planner.name)} constructed in {time.perf_counter() - t0:.2f} s")
    except Exception as exc:  # noqa: BLE001
        rep.fail("planner", f"cannot construct {cfg.planner.name!r} with options {cfg.planner.options}: "
                 f"{type(exc).__name__}: {exc}")


def check_link(cfg: Any, url: str | None, timeout_s: float, rep: Report) -> None:
    from flightstack.link.commander import Commander, LinkTimeoutError
    from flightstack.link.connection import LinkUrlError, MavlinkConnection
    from flightstack.link.profiles import profile_for

    url = url or cfg.link.url
    try:
        conn = MavlinkConnection(url, source_system=cfg.link.source_system, source_component=cfg.link.source_component,
                                 allow_non_loopback=cfg.link.allow_non_loopback)
    except LinkUrlError as exc:
        rep.fail("mavlink", str(exc))
        return
    except OSError as exc:
        rep.fail("mavlink", f"cannot open {url}: {exc.strerror or exc} (is another process, e.g. the flightstack "
                 "service, already using this port?)")
        return
    cmd = Commander(conn, profile=profile_for(cfg.link.autopilot), target_system=cfg.link.target_system,
                    target_component=cfg.link.target_component, heartbeat_hz=1.0, timesync_hz=0.0)
    try:
        try:
            hb = cmd.wait_heartbeat(timeout_s=timeout_s)
        except LinkTimeoutError:
            hint = ("is the autopilot powered and is mavlink-router forwarding to this port?" if url.startswith("udpin")
                    else "check the wiring, the baud rate and the autopilot's MAVLink port settings")
            rep.fail("mavlink", f"no HEARTBEAT from system {cfg.link.target_system} on {url} within {timeout_s:g} s; "
                     f"{hint}")
            return
        tel = cmd.telemetry()
        rep.ok("mavlink", f"HEARTBEAT from system {hb.system_id} (autopilot type {hb.autopilot}) on {url}: mode "
               f"{tel.mode.name}, {'ARMED' if tel.armed else 'disarmed'}")
        expected = {"px4": 12, "ardupilot": 3}[cfg.link.autopilot]
        if hb.autopilot != expected:
            rep.warn("mavlink", f"link.autopilot = {cfg.link.autopilot!r} but the HEARTBEAT says autopilot type "
                     f"{hb.autopilot} (12 = PX4, 3 = ArduPilot)")
        try:
            tel = cmd.wait_for(lambda t: t.position_age_s < 1.0 and t.attitude_age_s < 1.0, timeout_s,
                               "position and attitude telemetry")
            rep.ok("mavlink", f"telemetry: position {[round(float(v), 2) for v in tel.pos_enu_m]} m ENU, landed state "
                   f"{tel.landed_state.name}")
        except LinkTimeoutError:
            rep.fail("mavlink", "heartbeats arrive but no LOCAL_POSITION_NED/ATTITUDE_QUATERNION within "
                     f"{timeout_s:g} s: the autopilot has no position estimate or does not stream them on this link")
    finally:
        cmd.close()


def check_zenoh(cfg: Any, timeout_s: float, rep: Report) -> None:
    try:
        from flightstack.bus import BusConfigError, ObstacleMap, ObstacleSubscriber, open_session, zenoh_config
    except ImportError as exc:
        rep.fail("zenoh", f"cannot import the Zenoh bus ({exc}); pip install eclipse-zenoh")
        return
    oc = cfg.obstacles
    try:
        zc = zenoh_config(listen=list(oc.listen), connect=list(oc.connect))
    except BusConfigError as exc:
        rep.fail("zenoh", f"obstacles endpoints: {exc}")
        return
    try:
        session = open_session(zc)
    except Exception as exc:  # noqa: BLE001
        rep.fail("zenoh", f"cannot open a session (listen {oc.listen}, connect {oc.connect}): {exc}")
        return
    try:
        omap = ObstacleMap(cfg.vehicle.name)
        sub = ObstacleSubscriber(session, cfg.vehicle.name, omap)
        deadline = time.monotonic() + timeout_s
        peers: list = []
        while time.monotonic() < deadline:
            peers = list(session.info.peers_zid()) + list(session.info.routers_zid())
            if peers and (oc.source != "zenoh" or omap.snapshot is not None):
                break
            time.sleep(0.05)
        where = f"listen {oc.listen}, connect {oc.connect}"
        if peers:
            rep.ok("zenoh", f"session open ({where}), {len(peers)} peer(s)/router(s) connected")
        else:
            (rep.fail if oc.source == "zenoh" else rep.warn)(
                "zenoh", f"session open ({where}) but no peer connected within {timeout_s:g} s: is the perception "
                "process running on those endpoints?")
        if oc.source == "zenoh":
            snap = omap.snapshot
            if snap is None:
                rep.fail("zenoh", f"no obstacle snapshot on flightstack/{cfg.vehicle.name}/obstacles within "
                         f"{timeout_s:g} s ({omap.counts()})")
            else:
                rep.ok("zenoh", f"obstacles arriving: {len(snap.obstacles)} in the latest snapshot, "
                       f"age {omap.age_s():.2f} s")
        sub.close()
    finally:
        session.close()


def run(args: argparse.Namespace) -> int:
    rep = Report()
    cfg = check_config(args, rep)
    if cfg is not None:
        check_torch(cfg, rep)
        if not args.skip_planner:
            check_planner(cfg, rep)
        if not args.skip_link:
            check_link(cfg, args.link, args.timeout, rep)
        if not args.skip_zenoh:
            check_zenoh(cfg, args.timeout, rep)
    print(rep.render())
    print("doctor: " + ("problems found (FAIL lines above)" if rep.failed else "all checks passed"))
    sys.stdout.flush()
    return 1 if rep.failed else 0

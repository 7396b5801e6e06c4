"""`flightstack perception`: the simulated perception process (obstacles in the sensing box, over Zenoh).

Publishes full obstacle snapshots on ``flightstack/<vehicle>/obstacles`` at ``--rate-hz`` around the vehicle's
pose: the plant's ground truth (``flightstack/<vehicle>/sim/truth``, from the mock autopilot's truth feed;
default) or the vehicle's own ``flightstack/<vehicle>/state`` (``--pose-source state``). See
:mod:`sim.perception` for the sensing-box rule and the noise / dropout / late-message options.

Runs until SIGTERM / SIGINT (exit 0) or ``--duration``; bad options exit 2 with a message naming the option.
``--summary FILE`` writes the counters (ticks, sent, dropped, ...) as JSON on exit.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

logger = logging.getLogger(__name__)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    w = parser.add_argument_group("world (one of)")
    w.add_argument("--world", default=None, metavar="PATH",
                   help="world.json (as written by `fly/sitl --save`) or a flight folder holding one")
    w.add_argument("--scenario", default=None, metavar="NAME", help="a sim.world scenario (paper, wall, gap, corridor)")
    w.add_argument("--seed", type=int, default=0, help="scenario seed (with --scenario; default 0)")
    b = parser.add_argument_group("bus")
    b.add_argument("--vehicle", default="uav1", help="vehicle name (keys flightstack/<vehicle>/...; default uav1)")
    b.add_argument("--zenoh-connect", action="append", default=None, metavar="EP",
                   help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_CONNECT} when no "
                        "--zenoh-listen is given)")
    b.add_argument("--zenoh-listen", action="append", default=None, metavar="EP",
                   help="Zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7448")
    b.add_argument("--pose-source", choices=("truth", "state"), default="truth",
                   help="vehicle pose from flightstack/<vehicle>/sim/truth (ground truth, default) or "
                        "flightstack/<vehicle>/state (the vehicle's estimate)")
    b.add_argument("--max-pose-age", type=float, default=0.5, metavar="S",
                   help="skip a tick when the latest pose is older than S seconds (default 0.5)")
    s = parser.add_argument_group("sensing")
    s.add_argument("--rate-hz", type=float, default=10.0, help="snapshot rate, Hz (default 10)")
    s.add_argument("--sensing-box", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="sensing box size in metres, centred on the vehicle (default: the scenario's, 20 20 6)")
    s.add_argument("--ttl", type=float, default=None, metavar="S", help="time to live on every obstacle, s")
    n = parser.add_argument_group("imperfections (seeded by --noise-seed)")
    n.add_argument("--noise-translate", type=float, default=0.0, metavar="STD_M",
                   help="Gaussian obstacle translation, std dev per axis, m (default 0)")
    n.add_argument("--noise-inflate", type=float, default=0.0, metavar="STD_M",
                   help="half-normal outward face offset, std dev, m (default 0)")
    n.add_argument("--noise-allow-shrink", action="store_true",
                   help="let noise shrink obstacles below the truth (default: published ones contain the true ones)")
    n.add_argument("--dropout", type=float, default=0.0, metavar="P", help="share of snapshots not sent, 0 <= P < 1")
    n.add_argument("--stamp-lag", type=float, default=0.0, metavar="S",
                   help="stamp late snapshots S seconds before the send time")
    n.add_argument("--send-delay", type=float, default=0.0, metavar="S", help="send late snapshots S seconds late")
    n.add_argument("--late-share", type=float, default=1.0, metavar="P",
                   help="share of snapshots that are late (default 1: all, when --stamp-lag/--send-delay is set)")
    n.add_argument("--noise-seed", type=int, default=0, help="seed of the noise / dropout / late draws (default 0)")
    r = parser.add_argument_group("run")
    r.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    r.add_argument("--summary", default=None, metavar="FILE", help="write the counters as JSON here on exit")


def _fail(msg: str) -> int:
    sys.stderr.write(f"perception: {msg}\n")
    return 2


def run(args: argparse.Namespace) -> int:
    from flightstack.bus import ObstaclePublisher, open_session
    from flightstack.bus.schema import key_for
    from flightstack.bus.session import BusConfigError, zenoh_config
    from sim.perception import (
        PAPER_SENSING_BOX_M,
        PerceptionConfig,
        PerceptionConfigError,
        SimPerception,
        load_world_obstacles,
        pose_from_subscriber,
    )
    from sim.truth import TruthSubscriber

    # ---------------------------------------------------------------- validate everything before opening
    if (args.world is None) == (args.scenario is None):
        return _fail("give exactly one world: --world PATH (world.json) or --scenario NAME [--seed S]; got "
                     f"--world={args.world!r}, --scenario={args.scenario!r}")
    box = PAPER_SENSING_BOX_M
    try:
        if args.scenario is not None:
            from sim.world import ScenarioError, make_scenario

            try:
                scenario = make_scenario(args.scenario, args.seed)
            except ScenarioError as exc:
                return _fail(f"--scenario/--seed: {exc}")
            obstacles = list(scenario.obstacles)
            box = tuple(float(v) for v in scenario.sensing_box_m)
            source = f"scenario {args.scenario!r} seed {args.seed}"
        else:
            obstacles = load_world_obstacles(args.world)
            source = f"world {args.world!r}"
        if args.sensing_box is not None:
            box = tuple(args.sensing_box)
        if args.duration is not None and not (args.duration > 0):
            return _fail(f"--duration: got {args.duration!r}, expected > 0 seconds")
        cfg = PerceptionConfig(vehicle=args.vehicle, rate_hz=args.rate_hz, sensing_box_m=box,
                               translate_std_m=args.noise_translate, inflate_std_m=args.noise_inflate,
                               allow_shrink=args.noise_allow_shrink, dropout=args.dropout,
                               stamp_lag_s=args.stamp_lag, send_delay_s=args.send_delay,
                               late_share=args.late_share, ttl_s=args.ttl, max_pose_age_s=args.max_pose_age,
                               seed=args.noise_seed)
    except PerceptionConfigError as exc:
        return _fail(_cli_names(str(exc)))
    connect = list(args.zenoh_connect or [])
    listen = list(args.zenoh_listen or [])
    if not connect and not listen:
        connect = [DEFAULT_CONNECT]
    try:
        zcfg = zenoh_config("peer", listen=listen, connect=connect)
    except BusConfigError as exc:
        return _fail(f"--zenoh-connect/--zenoh-listen: {exc}")

    # ---------------------------------------------------------------- run
    stop = threading.Event()

    def _stop(signum: int, frame: object) -> None:
        # set from a helper thread: the interrupted main thread may hold the event's lock inside stop.wait()
        threading.Thread(target=stop.set, name="signal-stop", daemon=True).start()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        session = open_session(zcfg)
    except Exception as exc:  # zenoh raises its own error type (e.g. address already in use)
        sys.stderr.write(f"perception: cannot open the Zenoh session (listen={listen}, connect={connect}): {exc}\n")
        return 1
    perception = None
    try:
        pose_key = None if args.pose_source == "truth" else key_for(cfg.vehicle, "state")
        sub = TruthSubscriber(session, cfg.vehicle, key=pose_key)
        pub = ObstaclePublisher(session, cfg.vehicle)
        try:
            perception = SimPerception(obstacles, pub, cfg, pose_from_subscriber(sub, cfg.max_pose_age_s))
        except PerceptionConfigError as exc:
            return _fail(str(exc))
        sys.stdout.write(f"perception: {len(obstacles)} obstacles from {source}; publishing {pub.key} at "
                         f"{cfg.rate_hz:g} Hz, pose from {sub.key}; listen={listen} connect={connect}\n")
        sys.stdout.flush()
        perception.run(stop, duration_s=args.duration)
        counts = perception.counts()
        sys.stdout.write(f"perception: stopped: {json.dumps(counts)}; pose messages "
                         f"{json.dumps(sub.counts())}\n")
        sys.stdout.flush()
        if args.summary:
            out = perception.summary()
            out["pose"] = {"key": sub.key, **sub.counts()}
            Path(args.summary).write_text(json.dumps(out, indent=1), encoding="utf-8")
    finally:
        session.close()
    return 0


_FIELD_TO_OPTION = {
    "rate_hz": "--rate-hz", "sensing_box_m": "--sensing-box", "translate_std_m": "--noise-translate",
    "inflate_std_m": "--noise-inflate", "dropout": "--dropout", "stamp_lag_s": "--stamp-lag",
    "send_delay_s": "--send-delay", "late_share": "--late-share", "ttl_s": "--ttl",
    "max_pose_age_s": "--max-pose-age", "seed": "--noise-seed", "vehicle": "--vehicle",
}


def _cli_names(msg: str) -> str:
    """Prefix a PerceptionConfig message with the CLI option it concerns."""
    field = msg.split(":", 1)[0].split("[", 1)[0]
    opt = _FIELD_TO_OPTION.get(field)
    return f"{opt}: {msg}" if opt else msg

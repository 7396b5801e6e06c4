"""`flightstack sim-autopilot`: the mock PX4 (or, ``--personality ardupilot``, ArduCopter) autopilot (MAVLink 2
over UDP on 127.0.0.1) flying a RotorpyPlant.

Runs until SIGTERM / SIGINT (or ``--duration``); with ``--save DIR`` it writes ``DIR/trajectory.npz``
(ground truth at plant rate: ``t``, ``pos_enu``, ``quat_wxyz``, ``vel_enu``; setpoint arrival times
``setpoint_t``) and ``DIR/autopilot.json`` (events, max setpoint gap, packet counts) on exit.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--personality", choices=("px4", "ardupilot"), default="px4",
                        help="autopilot semantics: PX4 (default) or ArduCopter (sim.autopilot_ardupilot)")
    parser.add_argument("--listen-port", type=int, default=14580, help="UDP port to listen on (127.0.0.1)")
    parser.add_argument("--send-port", type=int, default=14540, help="UDP port to send to (127.0.0.1); 0 = "
                        "only answer senders")
    parser.add_argument("--system-id", type=int, default=1)
    parser.add_argument("--rate-hz", type=float, default=200.0, help="plant / control rate")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--start", nargs="+", default=["0", "0", "0"], metavar="E N U",
                        help="start position, ENU metres (on the ground: U = 0); 'E N U' or 'E,N,U'")
    parser.add_argument("--start-yaw", type=float, default=0.0, help="start heading, ENU radians")
    parser.add_argument("--wind", nargs="+", default=None, metavar="E N U",
                        help="constant wind, ENU m/s; 'E N U' or 'E,N,U'")
    parser.add_argument("--gust-std", type=float, default=0.0, help="seeded gusts, m/s standard deviation")
    parser.add_argument("--max-tilt", type=float, default=45.0,
                        help="tilt limit of the position controller, deg (PX4 MPC_TILTMAX_AIR)")
    parser.add_argument("--offboard-loss-timeout", type=float, default=1.0, help="COM_OF_LOSS_T, s")
    parser.add_argument("--failsafe-hold", type=float, default=5.0, help="hold before the failsafe landing, s")
    parser.add_argument("--takeoff-alt", type=float, default=2.5, help="MIS_TAKEOFF_ALT, m")
    parser.add_argument("--disarm-after-land", type=float, default=2.0, help="COM_DISARM_LAND, s")
    parser.add_argument("--disarm-preflight", type=float, default=10.0, help="COM_DISARM_PRFLT, s (0 = off)")
    parser.add_argument("--estimate-error", choices=("none", "px4"), default="none",
                        help="position estimate reported: exact truth (none, default) or truth + the estimator-error "
                             "model fitted to PX4 SIH (px4; sim.estimator_error, seeded by --seed)")
    parser.add_argument("--heartbeat-jitter", type=float, default=None, metavar="S",
                        help="heartbeat interval = 1.008 s + |N(0, S)| (default 0.004: PX4 idle, measured; 0.35: "
                             "PX4 on a loaded machine)")
    parser.add_argument("--heartbeat-on-change", action="store_true",
                        help="an extra HEARTBEAT at once on an arming or mode change (PX4 waits for its 1 Hz beat; "
                             "a fleet run uses it so two vehicles started together see their start together)")
    parser.add_argument("--streams", choices=("px4", "used"), default="used",
                        help="used (default): the messages the onboard process reads, at PX4's rates (~185 msgs/s); "
                             "px4: PX4's whole API-link volume (~400 msgs/s, measured)")
    parser.add_argument("--single-mode-ack", action="store_true",
                        help="one COMMAND_ACK per DO_SET_MODE (PX4 sends ACCEPTED, then the verdict)")
    parser.add_argument("--save", default=None, metavar="DIR", help="write trajectory.npz + autopilot.json here")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    faults = parser.add_argument_group("faults")
    faults.add_argument("--drop-rate", type=float, default=0.0, help="share of packets dropped (each way)")
    faults.add_argument("--latency", type=float, default=0.0, help="added one-way latency, s")
    faults.add_argument("--jitter", type=float, default=0.0, help="uniform extra latency 0..JITTER, s")
    faults.add_argument("--freeze-telemetry", type=float, nargs=2, default=None, metavar=("T0", "T1"),
                        help="no telemetry between T0 and T1 (s since start)")
    faults.add_argument("--freeze-mode", choices=("silent", "stale"), default="silent")
    faults.add_argument("--pilot-mode", nargs=2, default=None, metavar=("T", "MODE"),
                        help="switch to MODE (e.g. POSCTL, HOLD, LAND) at T s, as a pilot would")
    faults.add_argument("--deny-arm", action="store_true", help="preflight checks fail (arming denied)")
    faults.add_argument("--deny-takeoff", action="store_true", help="every takeoff command is refused (FAILED)")
    faults.add_argument("--fault-seed", type=int, default=0)
    from sim.truth import add_truth_arguments

    add_truth_arguments(parser)  # --zenoh-connect/--zenoh-listen EP, --vehicle, --truth-rate


def _vec3(name: str, values: list[str] | None) -> tuple[float, float, float] | None:
    if values is None:
        return None
    parts = [p for v in values for p in str(v).split(",") if p != ""]
    try:
        out = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--{name}: expected three numbers, got {' '.join(values)!r}") from None
    if len(out) != 3:
        raise ValueError(f"--{name}: expected three numbers (E N U), got {len(out)}: {' '.join(values)!r}")
    return out  # type: ignore[return-value]


def run(args: argparse.Namespace) -> int:
    from sim.autopilot import AutopilotConfig, AutopilotConfigError, MockAutopilot
    from sim.autopilot_faults import FaultConfig, FaultConfigError

    try:
        pilot = None
        if args.pilot_mode is not None:
            pilot = (float(args.pilot_mode[0]), str(args.pilot_mode[1]))
        faults = FaultConfig(drop_rate=args.drop_rate, latency_s=args.latency, jitter_s=args.jitter,
                             freeze_telemetry=tuple(args.freeze_telemetry) if args.freeze_telemetry else None,
                             freeze_mode=args.freeze_mode, pilot_mode_change=pilot, deny_arm=args.deny_arm,
                             deny_takeoff=args.deny_takeoff,
                             seed=args.fault_seed)
        hb = {} if args.heartbeat_jitter is None else {"heartbeat_jitter_s": args.heartbeat_jitter}
        if args.heartbeat_on_change:
            hb["heartbeat_on_change"] = True
        cfg = AutopilotConfig(listen_port=args.listen_port, send_port=args.send_port, system_id=args.system_id,
                              plant_rate_hz=args.rate_hz, seed=args.seed, start_enu_m=_vec3("start", args.start),
                              start_yaw_rad=args.start_yaw, wind_enu_mps=_vec3("wind", args.wind),
                              gust_std_mps=args.gust_std, max_tilt_deg=args.max_tilt,
                              offboard_loss_timeout_s=args.offboard_loss_timeout,
                              failsafe_hold_s=args.failsafe_hold, takeoff_alt_m=args.takeoff_alt,
                              disarm_after_land_s=args.disarm_after_land, disarm_preflight_s=args.disarm_preflight,
                              personality=args.personality, estimate_error=args.estimate_error,
                              px4_extra_streams=args.streams == "px4", mode_ack_twice=not args.single_mode_ack,
                              **hb)
    except (AutopilotConfigError, FaultConfigError, ValueError) as exc:
        sys.stderr.write(f"sim-autopilot: {exc}\n")
        return 2
    try:
        ap = MockAutopilot(cfg, faults)
    except AutopilotConfigError as exc:
        sys.stderr.write(f"sim-autopilot: {exc}\n")
        return 2

    def _stop(signum: int, frame: object) -> None:
        # not ap.stop() here: Event.set() takes the event's lock, which the interrupted main thread may hold inside
        # Event.wait() (the run loop's sleep): the handler then waits on it forever (seen once in CI: SIGINT ignored)
        threading.Thread(target=ap.stop, name="signal-stop", daemon=True).start()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        ap.open()
    except OSError as exc:
        sys.stderr.write(f"sim-autopilot: cannot open udp 127.0.0.1:{args.listen_port}: {exc}\n")
        return 1
    from flightstack.bus.session import BusConfigError
    from sim.truth import TruthConfigError, start_truth_from_args

    try:
        truth = start_truth_from_args(ap, args)  # None unless a Zenoh endpoint is given
    except (BusConfigError, TruthConfigError) as exc:
        sys.stderr.write(f"sim-autopilot: {exc}\n")
        return 2
    sys.stdout.write(f"sim-autopilot: listening on 127.0.0.1:{args.listen_port}, "
                     f"sending to 127.0.0.1:{args.send_port}\n")
    sys.stdout.flush()
    try:
        ap.run(duration_s=args.duration)
    finally:
        # the record first: a Zenoh session that hangs in close() (seen once: the process ignored SIGTERM for 20 s)
        # must not lose the ground truth the tests judge the flight on
        if args.save:
            ap.save(args.save)
            sys.stdout.write(f"sim-autopilot: saved {args.save}\n")
            sys.stdout.flush()
        if truth is not None and not _close_within(truth.close, CLOSE_TIMEOUT_S):
            sys.stderr.write(f"sim-autopilot: the Zenoh truth feed did not close within {CLOSE_TIMEOUT_S:g} s; "
                             "exiting without it\n")
            sys.stderr.flush()
            os._exit(0)  # the record is saved; do not wait for the session's threads
    return 0


CLOSE_TIMEOUT_S = 5.0


def _close_within(close: Callable[[], None], timeout_s: float) -> bool:
    """Run ``close`` on a daemon thread; True when it returned within ``timeout_s``."""
    t = threading.Thread(target=close, name="truth-close", daemon=True)
    t.start()
    t.join(timeout_s)
    return not t.is_alive()

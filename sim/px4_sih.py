"""Driver for real PX4 SITL with the SIH quadrotor (the px4-sitl kit's build), loopback only.

``with Px4Sih(log_dir=d) as px4:`` checks the build, starts PX4 in its own process group from a fresh
rootfs (as the kit's ``run_sih.sh`` does: airframe 10040 ``sihsim_quadx``, ``PX4_PARAM_<NAME>`` overrides),
waits until PX4 is ready (a HEARTBEAT and an EXTENDED_SYS_STATE on the GCS link, and "Ready for takeoff"
in PX4's console log), records SIH's ground truth in-process, and on exit stops PX4 (SIGINT, then SIGKILL,
to the whole group), writes ``truth.npz`` and copies the flight's ``.ulg`` files into ``log_dir``.

Links (all 127.0.0.1; fixed ports, so one PX4 at a time):

- API / offboard: PX4 listens on 14580 and sends to 14540 (``udpin://127.0.0.1:14540`` for the client);
- GCS: PX4 listens on 18570 and sends to 14550 (used here only while waiting for readiness, receive-only);
- SIH truth: HIL_STATE_QUATERNION at 25 Hz from 19450 to 19410 (:class:`TruthRecorder`, receive-only).

Truth frames (as the kit's ``truth.py``, then converted to the project's frames with
:mod:`flightstack.link.frames`): position from lat/lon/alt by PX4's azimuthal-equidistant projection about
the first sample, so ``pos_enu_m`` is metres from the true start (x east, y north, z up); ``vel_enu_mps``;
``quat_wxyz`` body FLU -> world ENU. ``t`` is ``time.time()`` at reception, ``t_mono`` ``time.monotonic()``,
``t_usec`` the message's ``time_usec`` (0 in this PX4 build: align with other streams by reception time).

Needs the kit's build: ``PX4_SITL_DIR`` (or ``sitl_dir=``) pointing at the WORKDIR of
``shared/px4-sitl/build.sh`` (it holds ``PX4/build/px4_sitl_default/bin/px4``).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flightstack.link import frames

logger = logging.getLogger(__name__)

__all__ = [
    "API_LISTEN_PORT",
    "API_SEND_PORT",
    "GCS_SEND_PORT",
    "TRUTH_PORT",
    "Px4Sih",
    "Px4SitlBusy",
    "Px4SitlError",
    "Px4SitlMissing",
    "TruthRecorder",
    "lla_to_ned_m",
    "px4_binary",
    "px4_sitl_dir",
]

HOST = "127.0.0.1"
API_LISTEN_PORT = 14580  # PX4 listens (the client sends here)
API_SEND_PORT = 14540  # PX4 sends here (the client binds it)
GCS_LISTEN_PORT = 18570
GCS_SEND_PORT = 14550
TRUTH_PORT = 19410
BUILD_REL = Path("PX4/build/px4_sitl_default")
AIRFRAME_SIH_QUADX = "10040"
R_EARTH_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH (MapProjection)
KIT_HINT = ("build PX4 SITL with the px4-sitl kit (shared/px4-sitl/README.md: fetch the mirrors it lists, "
            "run build.sh MIRROR_ROOT WORKDIR) and set PX4_SITL_DIR=WORKDIR")
LANDED_ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND


class Px4SitlError(RuntimeError):
    """PX4 SITL failed to start, become ready or stop."""


class Px4SitlMissing(Px4SitlError):  # noqa: N818 - the name the SITL harness asked for
    """No PX4 SITL build where PX4_SITL_DIR (or sitl_dir) points."""


class Px4SitlBusy(Px4SitlError):  # noqa: N818 - pairs with Px4SitlMissing
    """Another PX4 (or something else) already holds PX4's fixed loopback ports."""


def px4_sitl_dir(sitl_dir: str | Path | None = None) -> Path:
    """The kit's WORKDIR: ``sitl_dir`` if given, else ``$PX4_SITL_DIR``; raises :class:`Px4SitlMissing`
    (naming PX4_SITL_DIR and the kit) when unset or when it holds no PX4 build."""
    if sitl_dir is None:
        env = os.environ.get("PX4_SITL_DIR", "").strip()
        if not env:
            raise Px4SitlMissing(f"PX4_SITL_DIR is not set: {KIT_HINT}")
        sitl_dir, source = env, "PX4_SITL_DIR"
    else:
        source = "sitl_dir"
    d = Path(sitl_dir).expanduser()
    if not d.is_dir():
        raise Px4SitlMissing(f"{source}={str(d)!r}: no such directory (PX4_SITL_DIR must point at the px4-sitl "
                             f"kit's WORKDIR); {KIT_HINT}")
    px4_binary(d, source=source)
    return d.resolve()


def px4_binary(sitl_dir: Path, *, source: str = "PX4_SITL_DIR") -> Path:
    """The px4 binary of a kit WORKDIR, checked (with its ``etc``); :class:`Px4SitlMissing` otherwise."""
    build = Path(sitl_dir) / BUILD_REL
    binary = build / "bin" / "px4"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise Px4SitlMissing(f"{source}={str(sitl_dir)!r}: no px4 binary at {binary} (PX4_SITL_DIR must point at a "
                             f"finished build of the px4-sitl kit); {KIT_HINT}")
    if not (build / "etc").is_dir():
        raise Px4SitlMissing(f"{source}={str(sitl_dir)!r}: no {build / 'etc'} (incomplete build); {KIT_HINT}")
    return binary


def lla_to_ned_m(lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray,
                 ref: tuple[float, float, float]) -> np.ndarray:
    """lat/lon (deg), alt (m AMSL) -> (N, E, D) metres about ``ref`` = (lat0, lon0, alt0), PX4's
    MapProjection::project (azimuthal equidistant), ``(n, 3)``."""
    la, lo = np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float))
    la0, lo0 = math.radians(ref[0]), math.radians(ref[1])
    cos_dlon = np.cos(lo - lo0)
    arg = np.clip(np.sin(la0) * np.sin(la) + np.cos(la0) * np.cos(la) * cos_dlon, -1.0, 1.0)
    c = np.arccos(arg)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(np.abs(c) > 1e-12, c / np.sin(c), 1.0)
    n = k * (math.cos(la0) * np.sin(la) - math.sin(la0) * np.cos(la) * cos_dlon) * R_EARTH_M
    e = k * np.cos(la) * np.sin(lo - lo0) * R_EARTH_M
    return np.column_stack([n, e, -(np.asarray(alt_m, float) - ref[2])])


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


class TruthRecorder:
    """Receives SIH's HIL_STATE_QUATERNION on 127.0.0.1:``port`` in a thread (sends nothing).

    ``start()`` binds the port (before PX4 starts, so no sample is lost); ``stop()`` joins the thread.
    ``arrays()`` converts everything received so far; ``latest()`` the newest sample.
    """

    def __init__(self, port: int = TRUTH_PORT) -> None:
        self.port = int(port)
        self._rows: list[tuple[float, ...]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.n_bad = 0

    def start(self) -> None:
        if self._thread is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, self.port))
        s.settimeout(0.2)
        self._sock = s
        self._thread = threading.Thread(target=self._run, name="px4-sih-truth", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _run(self) -> None:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                break
            t, t_mono = time.time(), time.monotonic()
            try:
                msgs = parser.parse_buffer(data) or []
            except mavlink2.MAVError:
                self.n_bad += 1
                continue
            for m in msgs:
                if m.get_type() != "HIL_STATE_QUATERNION":
                    continue
                row = (t, t_mono, float(m.time_usec), m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3,
                       *(float(c) for c in m.attitude_quaternion), m.rollspeed, m.pitchspeed, m.yawspeed,
                       m.vx * 1e-2, m.vy * 1e-2, m.vz * 1e-2)
                with self._lock:
                    self._rows.append(row)

    def __len__(self) -> int:
        with self._lock:
            return len(self._rows)

    def arrays(self) -> dict[str, np.ndarray]:
        """t, t_mono, t_usec, lat_deg, lon_deg, alt_m, pos_ned_m, pos_enu_m, vel_ned_mps, vel_enu_mps,
        quat_wxyz (FLU -> ENU), quat_ned_frd_wxyz, rates_frd_radps, origin_lla (lat, lon, alt of the first
        sample, the origin of pos_*)."""
        with self._lock:
            a = np.asarray(self._rows, float).reshape(-1, 16)
        lat, lon, alt = a[:, 3], a[:, 4], a[:, 5]
        origin = (float(lat[0]), float(lon[0]), float(alt[0])) if len(a) else (math.nan,) * 3
        ned = lla_to_ned_m(lat, lon, alt, origin) if len(a) else np.zeros((0, 3))
        q_ned = a[:, 6:10]
        vel_ned = a[:, 13:16]
        return {
            "t": a[:, 0], "t_mono": a[:, 1], "t_usec": a[:, 2], "lat_deg": lat, "lon_deg": lon, "alt_m": alt,
            "pos_ned_m": ned, "pos_enu_m": frames.ned_to_enu(ned), "vel_ned_mps": vel_ned,
            "vel_enu_mps": frames.ned_to_enu(vel_ned),
            "quat_wxyz": frames.quat_ned_frd_to_enu_flu(q_ned) if len(a) else np.zeros((0, 4)),
            "quat_ned_frd_wxyz": q_ned, "rates_frd_radps": a[:, 10:13], "origin_lla": np.asarray(origin),
        }

    def pose_at(self, t: float, search: int = 50) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The true position (ENU, metres from the first sample) and attitude (``quat_wxyz``, FLU -> ENU) of the
        sample received nearest to ``t`` (``time.time()``) among the last ``search`` ones, and that sample's ``t``;
        None before any sample."""
        with self._lock:
            if not self._rows:
                return None
            first = self._rows[0]
            tail = self._rows[-search:]
        row = min(tail, key=lambda r: abs(r[0] - t))
        ned = lla_to_ned_m(np.array([row[3]]), np.array([row[4]]), np.array([row[5]]), first[3:6])[0]
        return frames.ned_to_enu(ned), frames.quat_ned_frd_to_enu_flu(np.asarray(row[6:10])), float(row[0])

    def latest(self) -> dict[str, np.ndarray] | None:
        """The newest sample as in :meth:`arrays` (one row, positions about the first sample), or None."""
        with self._lock:
            if not self._rows:
                return None
            first, last = self._rows[0], self._rows[-1]
        ned = lla_to_ned_m(np.array([last[3]]), np.array([last[4]]), np.array([last[5]]), first[3:6])[0]
        vel_ned = np.asarray(last[13:16])
        return {"t": np.float64(last[0]), "t_mono": np.float64(last[1]), "pos_enu_m": frames.ned_to_enu(ned),
                "vel_enu_mps": frames.ned_to_enu(vel_ned),
                "quat_wxyz": frames.quat_ned_frd_to_enu_flu(np.asarray(last[6:10]))}


class Px4Sih:
    """Real PX4 SITL (SIH quadrotor) as a context manager; see the module docstring.

    ``params``: PX4 parameters set at start-up (``PX4_PARAM_<NAME>``); ``nice``: the nice level of PX4;
    ``ready_timeout_s``: how long to wait for readiness before failing (stopping PX4 again).
    Attributes once started: ``pid``, ``pgid``, ``ready_after_s``, ``console_log`` (PX4's output), ``truth``
    (:class:`TruthRecorder`); after stop: ``ulogs`` (copied .ulg paths), ``returncode``.
    """

    def __init__(self, sitl_dir: str | Path | None = None, *, params: Mapping[str, float | int] | None = None,
                 log_dir: str | Path, nice: int = 0, ready_timeout_s: float = 60.0,
                 stop_timeout_s: float = 5.0) -> None:
        self.sitl_dir = px4_sitl_dir(sitl_dir)
        self.binary = px4_binary(self.sitl_dir)
        self.params = dict(params or {})
        for name, value in self.params.items():
            if not (isinstance(name, str) and name.isidentifier() and name.upper() == name):
                raise ValueError(f"params: {name!r} is not a PX4 parameter name (upper case, e.g. COM_OF_LOSS_T)")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"params[{name!r}] = {value!r}: expected a finite int or float")
        if not isinstance(nice, int) or not -20 <= nice <= 19:
            raise ValueError(f"nice: {nice!r}, expected an int in -20..19")
        if not (math.isfinite(ready_timeout_s) and ready_timeout_s > 0):
            raise ValueError(f"ready_timeout_s: {ready_timeout_s!r}, expected > 0")
        self.log_dir = Path(log_dir)
        self.nice = nice
        self.ready_timeout_s = float(ready_timeout_s)
        self.stop_timeout_s = float(stop_timeout_s)
        self.console_log = self.log_dir / "px4.log"
        self.truth = TruthRecorder()
        self.proc: subprocess.Popen[bytes] | None = None
        self.pid: int | None = None
        self.pgid: int | None = None
        self.t_start_mono: float | None = None
        self.ready_after_s: float | None = None
        self.ulogs: list[Path] = []
        self.returncode: int | None = None
        self._root: Path | None = None
        self._log_file: Any = None

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Px4Sih:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def start(self) -> None:
        """Start PX4 and the truth recorder; return once ready (:class:`Px4SitlError` on a timeout)."""
        if self.proc is not None:
            raise Px4SitlError("Px4Sih.start: already started")
        busy = [p for p in (API_LISTEN_PORT, GCS_LISTEN_PORT, GCS_SEND_PORT, TRUTH_PORT) if not _port_free(p)]
        if busy:
            raise Px4SitlBusy(f"UDP ports {busy} on {HOST} are in use: another PX4 SITL (or a client) is running; "
                              "run one PX4 instance at a time")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._root = Path(tempfile.mkdtemp(prefix="px4-sih-rootfs-"))  # fresh: no params/dataman/logs carried over
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_PARAM_")}
        env.update(PX4_SYS_AUTOSTART=AIRFRAME_SIH_QUADX, PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx")
        for name, value in self.params.items():
            env[f"PX4_PARAM_{name}"] = repr(value) if isinstance(value, float) else str(value)
        cmd = [str(self.binary), "-d", "-w", str(self._root), str(self.binary.parent.parent / "etc")]
        if self.nice:
            cmd = ["nice", "-n", str(self.nice), *cmd]
        self.truth.start()
        self._log_file = open(self.console_log, "wb")  # noqa: SIM115 - closed in stop()
        self.t_start_mono = time.monotonic()
        self.proc = subprocess.Popen(cmd, cwd=self._root, env=env, stdin=subprocess.DEVNULL, stdout=self._log_file,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self.pid = self.proc.pid
        self.pgid = os.getpgid(self.pid)
        logger.info("px4 pid %d (group %d) started from %s, rootfs %s, params %s, log %s", self.pid, self.pgid,
                    self.sitl_dir, self._root, self.params or "-", self.console_log)
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise

    def _wait_ready(self) -> None:
        assert self.proc is not None and self.t_start_mono is not None
        deadline = self.t_start_mono + self.ready_timeout_s
        heartbeat = landed = log_ready = False
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((HOST, GCS_SEND_PORT))  # PX4's GCS link sends here unasked; we never answer
            s.settimeout(0.2)
            while not (heartbeat and landed and log_ready):
                if self.proc.poll() is not None:
                    raise Px4SitlError(f"px4 exited by itself (status {self.proc.returncode}) before it was ready; "
                                       f"see {self.console_log}:\n{self._log_tail()}")
                if time.monotonic() > deadline:
                    raise Px4SitlError(
                        f"px4 not ready within {self.ready_timeout_s:.0f} s (heartbeat {heartbeat}, landed state "
                        f"{landed}, 'Ready for takeoff' in the log {log_ready}); see {self.console_log}:\n"
                        f"{self._log_tail()}")
                try:
                    data = s.recv(65535)
                except TimeoutError:
                    data = b""
                for m in (parser.parse_buffer(data) or []) if data else []:
                    if m.get_type() == "HEARTBEAT" and m.autopilot == mavlink2.MAV_AUTOPILOT_PX4:
                        heartbeat = True
                    elif m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == LANDED_ON_GROUND:
                        landed = True
                log_ready = log_ready or b"Ready for takeoff" in self.console_log.read_bytes()
        self.ready_after_s = time.monotonic() - self.t_start_mono
        logger.info("px4 ready after %.1f s (heartbeat, on ground, 'Ready for takeoff'); truth samples %d",
                    self.ready_after_s, len(self.truth))

    def _log_tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.console_log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no log)"

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def group_alive(self) -> bool:
        """Whether any process of PX4's process group is left."""
        if self.pgid is None:
            return False
        try:
            os.killpg(self.pgid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def stop(self) -> None:
        """Stop PX4 (SIGINT to the group, SIGKILL after ``stop_timeout_s``), stop the truth recorder, write
        ``truth.npz`` and copy the .ulg files into ``log_dir``. Idempotent."""
        if self.proc is not None and self.returncode is None:
            if self.proc.poll() is None:
                self._signal_group(signal.SIGINT)
                try:
                    self.proc.wait(timeout=self.stop_timeout_s)
                except subprocess.TimeoutExpired:
                    logger.warning("px4 pid %d ignored SIGINT for %.0f s; killing its group", self.pid,
                                   self.stop_timeout_s)
            self._signal_group(signal.SIGKILL)  # whatever is left of the group (children included)
            try:
                self.returncode = self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                raise Px4SitlError(f"px4 pid {self.pid} survived SIGKILL") from None
            logger.info("px4 pid %d stopped (status %s)", self.pid, self.returncode)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        self.truth.stop()
        try:
            if len(self.truth):
                self.save_truth(self.log_dir / "truth.npz")
        finally:
            self._collect_and_clean()

    def _collect_and_clean(self) -> None:
        if self._root is None:
            return
        try:
            for f in sorted(self._root.glob("log/*/*.ulg")):
                dst = self.log_dir / f.name
                shutil.copy2(f, dst)
                self.ulogs.append(dst)
        finally:
            shutil.rmtree(self._root, ignore_errors=True)
            self._root = None
        logger.info("px4 .ulg files: %s", [str(p) for p in self.ulogs] or "none (PX4 logs only while armed)")

    def _signal_group(self, sig: int) -> None:
        if self.pgid is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.pgid, sig)

    # ------------------------------------------------------------------ truth
    def truth_arrays(self) -> dict[str, np.ndarray]:
        """SIH truth received so far (see :meth:`TruthRecorder.arrays`)."""
        return self.truth.arrays()

    def save_truth(self, path: str | Path) -> Path:
        """Write the truth arrays to ``path`` (.npz)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "wb") as f:  # a file object: np.savez would append .npz to other names
            np.savez(f, **self.truth_arrays())
        return p

"""FlightRecorder: real .rrd files read back with rerun.chunk.RrdReader; failures never crash."""

from __future__ import annotations

import contextlib
import glob
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections import defaultdict

import numpy as np
import pytest

from flightstack.geometry import Polytope
from flightstack.planners.base import Plan, PlanStatus
from flightstack.record import FlightRecorder, quat_wxyz_to_xyzw

rrd = pytest.importorskip("rerun.chunk")  # rerun-sdk >= 0.41 (JetPack's 0.39 lacks rerun.chunk)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    for var in ("HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME"):
        monkeypatch.setenv(var, str(home))


def read_rrd(path) -> dict[str, list]:
    """entity path -> list of (record batch, is_static) of its chunks."""
    out: dict[str, list] = defaultdict(list)
    for chunk in rrd.RrdReader(path).stream():
        out[chunk.entity_path].append((chunk.to_record_batch(), chunk.is_static))
    return out


def column(chunks: list, name: str) -> list:
    rows = []
    for rb, _ in chunks:
        if name in rb.schema.names:
            rows.extend(rb.column(name).to_pylist())
    return rows


def make_plan(k: int) -> Plan:
    states = np.zeros((11, 9))
    states[:, 1] = 0.1 * k + np.linspace(0.0, 1.0, 11)
    states[:, 2] = 1.0
    return Plan(t0_s=0.1 * k, dt_s=0.1, states=states, inputs=np.zeros((10, 4)), status=PlanStatus.CONVERGED,
                iterations=5 + k, residuals={"primal": 1e-3 / (k + 1), "dual": 2e-3},
                timings_s={"dual": 0.01, "state": 0.002, "multiplier": 0.0005, "total": 0.02 + 0.001 * k},
                n_lcps=2720, min_alpha=1.5 - 0.01 * k)


@pytest.mark.parametrize("background", [True, False])
def test_flight_recording_reads_back(tmp_path, background: bool) -> None:
    path = tmp_path / "flight.rrd"
    obstacles = [Polytope.box([1, 1, 1], [3, 0, 1], name="wall"), Polytope.box([0.5, 2, 1], [0, 5, 1])]
    n = 30
    with FlightRecorder(path, background=background, recording_id="test-flight") as rec:
        rec.log_obstacles(obstacles, ids=["wall", "pillar/2"])  # '/' is made entity-safe
        rec.log_robot_parts([Polytope.box([0.1, 0.1, 0.05], name="body"),
                             Polytope.box([0.06, 0.06, 0.01], center=[0.15, 0.15, 0.0], name="rotor_fl")])
        rec.log_reference(np.c_[np.zeros(50), np.linspace(0, 70, 50), np.ones(50)])
        for k in range(n):
            yaw = 0.05 * k
            rec.log_step(0.1 * k, pos_enu_m=[0.0, 0.1 * k, 1.0], quat_wxyz=[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)],
                         plan=make_plan(k), deadline_misses=k // 10, setpoint_gap_s=0.02)
        rec.log_event(1.0, "mode OFFBOARD -> HOLD", "WARN")
        rec.log_event(2.0, "failsafe: stale obstacle map", "ERROR")
        assert rec.flush(10.0)
        stats = rec.timing_stats()
    assert rec.ok and rec.error is None
    assert stats["calls"] >= 3 * n and stats["dropped"] == 0
    assert 0.0 < stats["mean_s"] <= stats["max_s"] and stats["work_items"] >= stats["calls"] - 1

    data = read_rrd(path)
    assert {"/world", "/world/obstacles/wall", "/world/obstacles/pillar_2", "/world/vehicle",
            "/world/vehicle/parts/body", "/world/vehicle/parts/rotor_fl", "/world/reference", "/world/plan",
            "/world/trail", "/events", "/metrics/solve_time_s/total", "/metrics/solve_time_s/dual",
            "/metrics/admm/iterations", "/metrics/admm/residual/primal", "/metrics/admm/n_lcps",
            "/metrics/safety/min_alpha", "/metrics/safety/deadline_misses", "/metrics/safety/setpoint_gap_s",
            "/metrics/recorder/log_time_s"} <= set(data)
    # world: static, RIGHT_HAND_Z_UP = (Right, Forward... ) encoded as xyz = (3, 5, 1) in rerun
    (world,) = data["/world"]
    assert world[1] and column([world], "ViewCoordinates:xyz") == [[[3, 5, 1]]]
    # obstacles: static meshes of 12 triangles (36 flat-shaded corners) lying on the box surface
    wall = data["/world/obstacles/wall"]
    assert all(static for _, static in wall)
    (verts,) = column(wall, "Mesh3D:vertex_positions")
    V = np.array(verts)
    assert V.shape == (36, 3) and np.all(obstacles[0].contains(V, tol=1e-6))
    assert len(column(wall, "Mesh3D:triangle_indices")[0]) == 12
    # vehicle: one transform per step, quaternion converted to xyzw
    veh = data["/world/vehicle"]
    trans = column(veh, "Transform3D:translation")
    quats = column(veh, "Transform3D:quaternion")
    assert len(trans) == n and len(quats) == n
    np.testing.assert_allclose(trans[-1][0], [0.0, 0.1 * (n - 1), 1.0], atol=1e-6)
    yaw = 0.05 * (n - 1)
    np.testing.assert_allclose(quats[-1][0], [0, 0, math.sin(yaw / 2), math.cos(yaw / 2)], atol=1e-6)
    # timeline flight_time is a duration
    times = column(veh, "flight_time")
    assert len(times) == n and abs(times[-1].total_seconds() - 0.1 * (n - 1)) < 1e-6
    # plan per step (11 points), trail grows, reference static
    assert len(column(data["/world/plan"], "LineStrips3D:strips")) == n
    assert len(column(data["/world/plan"], "LineStrips3D:strips")[0][0]) == 11
    # trail: re-logged every 0.5 s of flight time, points 0.1 m apart (>= the 0.05 m spacing)
    trail = column(data["/world/trail"], "LineStrips3D:strips")
    assert len(trail) == 6  # t = 0.1 (first with 2 points), 0.6, 1.1, ..., 2.6
    last = np.array(trail[-1][0])
    np.testing.assert_allclose(last[:, 1], 0.1 * np.arange(len(last)), atol=1e-6)
    assert len(last) == 27
    assert all(static for _, static in data["/world/reference"])
    # scalars: values per step
    tot = [v[0] for v in column(data["/metrics/solve_time_s/total"], "Scalars:scalars")]
    np.testing.assert_allclose(sorted(tot), [0.02 + 0.001 * k for k in range(n)])
    its = sorted(v[0] for v in column(data["/metrics/admm/iterations"], "Scalars:scalars"))
    assert its == [5.0 + k for k in range(n)]
    dm = [v[0] for v in column(data["/metrics/safety/deadline_misses"], "Scalars:scalars")]
    assert max(dm) == 2.0
    # events
    texts = [t[0] for t in column(data["/events"], "TextLog:text")]
    assert texts == ["mode OFFBOARD -> HOLD", "failsafe: stale obstacle map"]
    assert [lv[0] for lv in column(data["/events"], "TextLog:level")] == ["WARN", "ERROR"]
    # a default blueprint was written alongside the recording
    reader = rrd.RrdReader(path)
    assert [r.recording_id for r in reader.recordings()] == ["test-flight"]
    assert len(reader.blueprints()) == 1


def test_per_step_obstacles_and_rejection_events(tmp_path) -> None:
    from flightstack.bus import ObstacleMap

    path = tmp_path / "map.rrd"
    omap = ObstacleMap(check_stamps=False)
    omap.ingest(b"{broken")
    with FlightRecorder(path) as rec:
        rec.log_obstacles({"a": Polytope.box([1, 1, 1]), "b": Polytope.box([1, 1, 1], [5, 0, 0]),
                           "c": Polytope.box([1, 1, 1], [0, 5, 0])}, t_s=0.0)
        # a unchanged (not re-logged), b disappears (cleared), c moved (re-logged)
        rec.log_obstacles({"a": Polytope.box([1, 1, 1]), "c": Polytope.box([1, 1, 1], [0, 5.5, 0])}, t_s=0.1)
        rec.log_obstacles({"b": Polytope.box([1, 1, 1], [5, 0, 0])}, t_s=0.2)  # b back, a and c cleared
        rec.log_rejections(0.1, omap.stats.drain_rejections())
    data = read_rrd(path)
    assert len(column(data["/world/obstacles/a"], "Mesh3D:vertex_positions")) == 1
    c_verts = column(data["/world/obstacles/c"], "Mesh3D:vertex_positions")
    assert len(c_verts) == 2 and max(v[1] for v in c_verts[-1]) == pytest.approx(6.5)
    assert column(data["/world/obstacles/a"], "Clear:is_recursive") == [[True]]
    assert not any(static for _, static in data["/world/obstacles/b"])
    assert len(column(data["/world/obstacles/b"], "Mesh3D:vertex_positions")) == 2
    assert column(data["/world/obstacles/b"], "Clear:is_recursive") == [[True]]
    clear_t = [t for rb, _ in data["/world/obstacles/b"] if "Clear:is_recursive" in rb.schema.names
               for t in rb.column("flight_time").to_pylist()]
    assert [t.total_seconds() for t in clear_t] == [pytest.approx(0.1)]
    ((text,),) = column(data["/events"], "TextLog:text")
    assert "json" in text and "rejected" in text
    assert omap.stats.drain_rejections() == []


def test_quaternion_conversion() -> None:
    assert quat_wxyz_to_xyzw([1.0, 0.1, 0.2, 0.3]) == [0.1, 0.2, 0.3, 1.0]


def _unwritable_paths(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    paths = [("under-a-file", blocker / "sub" / "flight.rrd")]
    if os.path.exists("/dev/full"):
        paths.append(("dev-full", "/dev/full"))
    if os.geteuid() != 0:  # root ignores directory permissions
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        paths.append(("read-only-dir", ro / "flight.rrd"))
    return paths


@pytest.mark.parametrize("background", [True, False])
def test_unwritable_path_warns_and_never_raises(tmp_path, caplog, background: bool) -> None:
    for label, path in _unwritable_paths(tmp_path):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="flightstack.record.recorder"):
            rec = FlightRecorder(path, background=background)
            for k in range(20):
                rec.log_step(0.1 * k, pos_enu_m=[0, 0, k], quat_wxyz=[1, 0, 0, 0], plan=make_plan(k))
                rec.log_event(0.1 * k, "event")
            assert not rec.flush(1.0)
            rec.close()
        assert not rec.ok, label
        assert rec.error and ("cannot open" in rec.error or "write failed" in rec.error), label
        assert any("recording to" in r.getMessage() and "stopped" in r.getMessage() for r in caplog.records), label
        assert rec.timing_stats()["calls"] >= 40


def test_disk_full_mid_flight_in_a_subprocess(tmp_path) -> None:
    """RLIMIT_FSIZE makes writes fail with EFBIG after a few kB, like a full disk during a flight."""
    script = textwrap.dedent(f"""
        import logging, resource, signal, sys
        logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(name)s %(message)s")
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        import numpy as np
        from flightstack.record import FlightRecorder
        resource.setrlimit(resource.RLIMIT_FSIZE, (30000, 30000))
        rec = FlightRecorder({str(tmp_path / "full.rrd")!r}, check_period_s=0.2)
        for k in range(400):
            rec.log_plan(0.1 * k, np.random.rand(30, 9))
            rec.log_scalar(0.1 * k, "x", float(k))
        rec.flush(5.0)
        rec.close(5.0)
        print("RESULT", rec.ok, rec.timing_stats()["calls"], flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, env=dict(os.environ))
    out_lines: list[str] = []
    try:
        for line in proc.stdout:  # bounded by the kill below / the test timeout
            out_lines.append(line)
            if line.startswith("RESULT"):
                break
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            # Known rerun 0.41 issue: after its file writer failed, rerun's atexit shutdown can block
            # forever. The flight side (above) has finished; stop the process.
            proc.kill()
            proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = "".join(out_lines)
    assert "RESULT False 801" in out, out[-2000:]
    assert "write failed" in out
    assert os.path.getsize(tmp_path / "full.rrd") <= 30000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_viewer_does_not_stop_the_file(tmp_path) -> None:
    path = tmp_path / "tee.rrd"
    rec = FlightRecorder(path, connect_url=f"rerun+http://127.0.0.1:{_free_port()}/proxy", check_period_s=0.5)
    for k in range(10):
        rec.log_scalar(0.1 * k, "x", float(k))
    rec.close(timeout_s=10.0)
    assert rec.ok  # the file
    data = read_rrd(path)
    assert len(column(data["/metrics/x"], "Scalars:scalars")) == 10


def _group_alive(pgid: int) -> bool:
    """A live (not zombie) process in group ``pgid`` (Linux /proc; zombies are left to whoever reaps orphans)."""
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat) as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def _stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the whole process group (then SIGKILL after 10 s); waits for the launcher and the group."""
    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 10.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=wait_s)
        deadline = time.monotonic() + wait_s
        while _group_alive(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        if proc.poll() is not None and not _group_alive(proc.pid):
            return


def test_streams_to_a_real_rerun_server(tmp_path) -> None:
    """connect_url: a real `rerun --save` process on 127.0.0.1 receives the stream and writes it out."""
    exe = os.path.join(os.path.dirname(sys.executable), "rerun")
    if not os.path.exists(exe):
        pytest.skip("rerun CLI not installed next to the interpreter")
    port = _free_port()
    out = tmp_path / "server.rrd"
    # its own process group: `rerun` is a Python launcher whose child is the server binary, and terminating only
    # the launcher left the server running after the test (found as idle `rerun_cli/rerun --save` processes)
    proc = subprocess.Popen([exe, "--save", str(out), "--port", str(port), "--bind", "127.0.0.1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ),
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        rec = FlightRecorder(None, connect_url=f"rerun+http://127.0.0.1:{port}/proxy")
        assert rec.path is None  # streaming only
        for k in range(10):
            rec.log_scalar(0.1 * k, "x", float(k))
        assert rec.flush(10.0)
        rec.close(10.0)
        assert rec.ok and rec.stream_ok
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 0):
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        _stop_group(proc)
    assert not _group_alive(proc.pid)  # the server binary is gone too
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a killed server leaves no footer: "legacy format" warning
        data = read_rrd(out)
    assert [v[0] for v in column(data["/metrics/x"], "Scalars:scalars")] == [float(k) for k in range(10)]

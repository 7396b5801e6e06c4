"""The Ray runner of the paper benchmark (:mod:`sim.bench_ray`): a local Ray instance on 127.0.0.1 (dashboard off,
2 CPUs) runs two short trials whose records equal the local process pool's, a resume runs nothing new, every
socket Ray listens on is a loopback one, and without Ray ``--ray`` fails naming the extra to install."""

from __future__ import annotations

import importlib.util
import ipaddress
import json
import math
import os
import shlex
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from flightstack.cli import main
from sim.bench import BenchError, load_results, run_benchmark

ROOT = Path(__file__).resolve().parents[1]
HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (pip install 'flightstack[ray]')")
#: Measured wall clock (differs between any two runs); everything else must agree.
WALL_CLOCK = {"wall_time_s", "compute", "solve_times_s"}
TRIALS = {"methods": ["proposed"], "seeds": [0, 1], "scenario": "wall", "compute_scale": 0.0, "max_time_s": 1.0}


def _same(a: Any, b: Any) -> bool:
    """Equal, floats to 1e-9 relative: a trial that is not the first in its worker process can differ in the last
    bit (planner state kept between trials; the local pool with --workers 1 and 2 differs the same way)."""
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _listening_addresses(pids: set[int]) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state held by ``pids`` (from /proc)."""
    inodes = set()
    for p in pids:
        try:
            for fd in Path(f"/proc/{p}/fd").iterdir():
                link = os.readlink(fd)
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:  # exited meanwhile, or not ours to read
            continue
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:  # 0A: LISTEN
                continue
            hex_ip, hex_port = f[1].split(":")
            raw = bytes.fromhex(hex_ip)
            raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))  # per 32-bit word, host order
            out.append((str(ipaddress.ip_address(raw)), int(hex_port, 16)))
    return out


def _cli_args(out: Path) -> list[str]:
    """``flightstack bench paper`` arguments for one short trial into ``out``."""
    return [
        *shlex.split("bench paper --scenario wall --trials 1 --methods proposed --no-progress --no-plots"),
        "--out",
        str(out),
    ]


def _is_loopback(addr: str) -> bool:
    ip = ipaddress.ip_address(addr)
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


@needs_ray
@pytest.mark.timeout(150)
def test_ray_records_equal_the_local_pool_and_resume(tmp_path, monkeypatch):
    import ray

    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")  # `local` starts its own instance, whatever this points at

    from sim.bench_ray import RayRunner

    local = run_benchmark(tmp_path / "pool", workers=2, progress=False, **TRIALS)
    runner = RayRunner("local", threads_per_trial=1, num_cpus=2)
    seen: list[tuple[str, int]] = []
    node_ips: list[str] = []

    def during_the_run(rec: dict[str, Any]) -> None:  # Ray is up while the records arrive
        node_ips.append(ray.util.get_node_ip_address())
        seen.extend(_listening_addresses(_descendants(os.getpid()) | {os.getpid()}))

    try:
        remote = run_benchmark(tmp_path / "ray", progress=False, runner=runner, on_record=during_the_run, **TRIALS)
    finally:
        if ray.is_initialized():  # the runner shuts down what it started; this only guards a failure
            ray.shutdown()
    assert not ray.is_initialized()
    assert os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") is None  # restored after the run

    assert node_ips == ["127.0.0.1", "127.0.0.1"]
    assert seen, "no listening socket of the Ray processes found"
    assert all(_is_loopback(a) for a, _ in seen), f"Ray listened outside loopback: {sorted(set(seen))}"

    by_key = {(r["seed"], r["method"]): r for r in local}
    assert sorted(by_key) == sorted((r["seed"], r["method"]) for r in remote) == [(0, "proposed"), (1, "proposed")]
    for r in remote:
        a = {k: v for k, v in by_key[(r["seed"], r["method"])].items() if k not in WALL_CLOCK}
        b = {k: v for k, v in r.items() if k not in WALL_CLOCK}
        assert a.keys() == b.keys() and _same(a, b), (a, b)
        assert r["outcome"] != "error" and r["compute"]["n"] == len(r["solve_times_s"]) == r["n_plans"] > 0
    assert load_results(tmp_path / "ray") == remote
    run = json.loads((tmp_path / "ray" / "run.json").read_text())
    assert run["runner"] == {"kind": "ray", "address": "local", "num_cpus_per_task": 1, "local_num_cpus": 2}
    assert run["threads_per_trial"] == 1 and run["workers"] is None

    again: list[dict[str, Any]] = []
    resumed = run_benchmark(
        tmp_path / "ray", progress=False, runner=runner, resume=True, on_record=again.append, **TRIALS
    )
    assert again == [] and resumed == remote and not ray.is_initialized()  # nothing to run: Ray is not started
    with pytest.raises(BenchError, match="planner_options"):
        run_benchmark(
            tmp_path / "ray",
            progress=False,
            runner=runner,
            resume=True,
            planner_options={"proposed": {"budget_s": 0.2}},
            **TRIALS,
        )


def test_ray_missing_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    from sim.bench_ray import RayRunner

    with pytest.raises(BenchError, match=r"pip install 'flightstack\[ray\]'"):
        RayRunner("local")
    out = tmp_path / "run"
    code = main([*_cli_args(out), "--ray", "local"])
    err = capsys.readouterr().err
    assert code == 2 and "--ray: Ray is not installed" in err and "pip install 'flightstack[ray]'" in err, err
    assert not out.exists()


def test_ray_cli_option_errors(tmp_path, capsys):
    base = _cli_args(tmp_path / "r")
    assert main([*base, "--threads-per-trial", "2"]) == 2
    assert "--threads-per-trial: 2 is for --ray only" in capsys.readouterr().err
    assert main([*base, "--ray", "auto", "--workers", "3"]) == 2
    assert "--workers: 3 is not used with --ray auto" in capsys.readouterr().err
    with pytest.raises(BenchError, match="--threads-per-trial: 0"):
        from sim.bench_ray import RayRunner

        RayRunner("local", threads_per_trial=0)
    assert not (tmp_path / "r").exists()


def test_ray_address_checks():
    from sim.bench_ray import RayRunner

    with pytest.raises(BenchError, match="HOST:PORT"):
        RayRunner("10.0.0.1")  # no port
    if not HAVE_RAY:
        return
    assert RayRunner("local").loopback and RayRunner("127.0.0.1:6379").loopback and RayRunner("[::1]:1").loopback
    assert not RayRunner("auto").loopback and not RayRunner("10.0.0.1:6379").loopback
    with socket.socket() as s:  # a port nothing listens on: refused at once, not retried for minutes
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(BenchError, match="nothing answers"):
        RayRunner(f"127.0.0.1:{port}").run([{"seed": 0, "method": "proposed"}], lambda rec: None)


def test_nothing_imports_ray_until_a_ray_run():
    code = (
        "import sys, flightstack.cli, flightstack.commands.bench, sim.bench, sim.bench_ray; "
        "sys.exit('ray' in sys.modules)"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, f"ray was imported: {p.stderr[-2000:]}"

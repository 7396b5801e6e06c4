"""sim.cpu_hog.CpuHog: real spinning processes in one process group, all gone after exit; the cpu-hog fault."""

from __future__ import annotations

import os
import time

import pytest

from flightstack.sitl.faults import parse_fault
from sim.cpu_hog import CpuHog, process_cpu_s


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_hog_spins_in_its_own_group_and_is_gone_after_exit():
    with CpuHog(1) as hog:
        pids = hog.pids
        assert len(pids) == 1 and hog.running
        assert os.getpgid(pids[0]) == hog.pgid == pids[0] != os.getpgid(0)
        c0 = hog.cpu_time_s()
        time.sleep(1.0)
        c1 = hog.cpu_time_s()
        assert c1 - c0 > 0.3, (c0, c1)  # a busy process: most of a core, even on a shared machine
    assert not hog.running
    assert not any(_alive(p) for p in pids)
    rec = hog.record()
    assert rec["pids"] == pids and rec["n_cores"] == 1 and rec["cpu_s"] >= c1 and rec["held_s"] >= 1.0


def test_hog_n_processes_share_one_group():
    n = min(2, os.cpu_count() or 1)
    with CpuHog(n, nice=5) as hog:
        assert len(set(hog.pids)) == n
        assert {os.getpgid(p) for p in hog.pids} == {hog.pgid}
        time.sleep(0.3)
        assert all(os.getpriority(os.PRIO_PROCESS, p) >= 5 for p in hog.pids)
    assert not any(_alive(p) for p in hog.pids)


def test_hog_duration_bounds_it():
    hog = CpuHog(1, duration_s=0.5).start()
    try:
        deadline = time.monotonic() + 10.0
        while hog.running and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not hog.running  # the spinner stopped itself (and the timer stops the group)
    finally:
        hog.stop()
    assert process_cpu_s(hog.pids[0]) == 0.0


@pytest.mark.parametrize("kw, field", [
    ({"n_cores": 0}, "n_cores"), ({"n_cores": (os.cpu_count() or 1) + 1}, "n_cores"), ({"n_cores": 1.5}, "n_cores"),
    ({"n_cores": True}, "n_cores"), ({"n_cores": 1, "duration_s": 0}, "duration_s"),
    ({"n_cores": 1, "duration_s": float("inf")}, "duration_s"), ({"n_cores": 1, "nice": -1}, "nice"),
    ({"n_cores": 1, "nice": 20}, "nice")])
def test_hog_bad_arguments_name_the_field(kw, field):
    n = kw.pop("n_cores")
    with pytest.raises(ValueError, match=field):
        CpuHog(n, **kw)


def test_hog_starts_once():
    with CpuHog(1) as hog, pytest.raises(RuntimeError, match="already started"):
        hog.start()


def test_parse_cpu_hog_fault():
    f = parse_fault("cpu-hog@2.5:1")
    assert (f.kind, f.t_s, f.hog_cores, f.hog_duration_s) == ("cpu-hog", 2.5, 1, None)
    g = parse_fault("cpu-hog@0:1:10")
    assert (g.hog_cores, g.hog_duration_s, g.duration_s) == (1, 10.0, 10.0)
    for bad, msg in [("cpu-hog@0", "core count"), ("cpu-hog@0:x", "core count"), ("cpu-hog@0:0", "n_cores"),
                     ("cpu-hog@0:999", "n_cores"), ("cpu-hog@0:1:y", "not a number"),
                     ("cpu-hog@0:1:-2", "duration_s")]:
        with pytest.raises(ValueError, match=msg):
            parse_fault(bad)

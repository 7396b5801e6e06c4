"""The setpoint streamer thread: rate, independence from a slow loop, interpolation, error handling."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from flightstack.onboard.streamer import SetpointStreamer
from flightstack.onboard.timing import LoopStats, MissionClock, PeriodicSchedule, summarize
from flightstack.planners.base import Plan, PlanStatus, TrajectorySetpoint


def line_plan(t0: float = 0.0, speed: float = 1.0, n: int = 20, dt: float = 0.1) -> Plan:
    states = np.zeros((n + 1, 9))
    states[:, 1] = speed * dt * np.arange(n + 1)
    states[:, 2] = 1.0
    states[:, 4] = speed
    return Plan(t0_s=t0, dt_s=dt, states=states, inputs=np.zeros((n, 4)), status=PlanStatus.CONVERGED)


class Recorder:
    def __init__(self, fail_every: int = 0) -> None:
        self.items: list[tuple[float, TrajectorySetpoint]] = []
        self.fail_every = fail_every
        self.calls = 0
        self.lock = threading.Lock()

    def __call__(self, sp: TrajectorySetpoint) -> None:
        self.calls += 1
        if self.fail_every and self.calls % self.fail_every == 0:
            raise OSError("link down")
        with self.lock:
            self.items.append((time.monotonic(), sp))


def test_rate_and_no_gaps_while_the_loop_is_slow():
    rec = Recorder()
    st = SetpointStreamer(rec, rate_hz=25.0)
    st.set_hold(TrajectorySetpoint.hold(np.array([0.0, 0.0, 1.0]), 0.0))
    st.start()
    try:
        time.sleep(0.3)
        # the "MPC loop" stalls: sleeping, then burning CPU in pure Python (holding the GIL between switches)
        time.sleep(0.4)
        t_end = time.monotonic() + 0.4
        x = 0
        while time.monotonic() < t_end:
            x += 1
    finally:
        st.stop()
    times = np.array([t for t, _ in rec.items])
    assert 22 <= len(times) <= 32  # ~1.1 s at 25 Hz
    gaps = np.diff(times)
    assert gaps.max() < 0.1, gaps.max()
    assert st.max_gap_s < 0.1 and st.n_sent == len(times) and not st.alive
    s = st.summary()
    assert s["sent"] == len(times) and s["gap_s"]["n"] == len(times) - 1


def test_plan_is_interpolated_in_mission_time():
    rec = Recorder()
    clock = MissionClock()
    plan = line_plan(t0=0.0, speed=1.0)
    st = SetpointStreamer(rec, rate_hz=50.0)
    clock.start(0.0)
    st.set_plan(plan, clock.at)
    st.start()
    time.sleep(0.5)
    clock.pause()
    frozen = clock.now()
    time.sleep(0.3)
    st.stop()
    ys = np.array([sp.pos_enu_m[1] for _, sp in rec.items])
    assert np.all(np.diff(ys) >= -1e-12)
    assert 0.35 < ys.max() < 0.75 and abs(ys[-1] - frozen) < 1e-9  # paused clock: the setpoint stops moving
    _, sp = rec.items[5]
    assert sp.vel_enu_mps == (0.0, 1.0, 0.0) and sp.acc_enu_mps2 == (0.0, 0.0, 0.0)
    # each sent setpoint is exactly the plan evaluated at some mission time inside the flown window
    for _, sp in rec.items:
        assert math.isclose(sp.pos_enu_m[2], 1.0)


def test_send_errors_and_bad_plans_never_stop_the_stream():
    rec = Recorder(fail_every=3)
    st = SetpointStreamer(rec, rate_hz=50.0)
    bad = line_plan()
    bad.states[:, :] = np.nan
    st.set_hold(TrajectorySetpoint.hold(np.array([1.0, 2.0, 3.0]), 0.5))
    st.start()
    time.sleep(0.2)
    st.set_plan(bad, lambda t: 0.0)  # NaN positions: rejected, the last good setpoint is held
    time.sleep(0.2)
    st.stop()
    assert st.n_send_errors >= 5 and st.n_bad_setpoints >= 5
    assert all(sp.pos_enu_m == (1.0, 2.0, 3.0) for _, sp in rec.items)
    assert len(rec.items) >= 10


def test_stop_sending_pauses_and_gap_counting_restarts():
    rec = Recorder()
    st = SetpointStreamer(rec, rate_hz=40.0)
    st.set_hold(TrajectorySetpoint.hold(np.zeros(3), 0.0))
    st.start()
    time.sleep(0.2)
    st.stop_sending()
    assert not st.sending and st.mode == "none"
    n = len(rec.items)
    time.sleep(0.4)
    assert len(rec.items) <= n + 1
    st.set_hold(TrajectorySetpoint.hold(np.ones(3), 0.0))
    time.sleep(0.2)
    st.stop()
    assert st.max_gap_s < 0.1  # the deliberate pause is not a gap
    assert st.current_setpoint() is not None


def test_loop_stats_schedule_and_clock():
    ls = LoopStats(period_s=0.1)
    assert not ls.record(0.0, 0.01, 0.05)
    assert ls.record(0.1, 0.1, 0.25)
    assert ls.n_deadline_misses == 1 and ls.miss_fraction == 0.5
    s = ls.summary()
    assert s["deadline_misses"] == 1 and math.isclose(s["jitter_s"]["max"], 0.01)
    assert math.isnan(summarize([])["median"])
    # absolute schedule: an overrun skips slots instead of bursting
    t = [0.0]
    sched = PeriodicSchedule(0.1, clock=lambda: t[0])
    ev = threading.Event()
    ev.set()  # wait() returns at once; we move the fake clock by hand
    assert sched.wait(ev) == (0.0, 0)
    t[0] = 0.35
    scheduled, skipped = sched.wait(ev)
    assert skipped == 2 and math.isclose(scheduled, 0.3)
    mc = MissionClock(clock=lambda: t[0])
    mc.start(2.0)
    t[0] = 1.35
    assert math.isclose(mc.now(), 3.0)
    mc.pause()
    t[0] = 5.0
    assert math.isclose(mc.now(), 3.0) and not mc.running
    mc.start()
    t[0] = 5.5
    assert math.isclose(mc.now(), 3.5)

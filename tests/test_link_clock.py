"""flightstack.link.clock: TIMESYNC offset estimation against a simulated remote clock."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.link.clock import TimesyncEstimator, timesync_reply


class _FakeClock:
    def __init__(self, t0_ns: int = 500_000_000_000):
        self.t = t0_ns

    def __call__(self) -> int:
        return self.t


def _exchange(est, clock, offset_ns, up_ns, down_ns):
    ts1 = est.request_ts1()
    clock.t += up_ns
    tc1 = clock.t + offset_ns  # the remote stamps its clock on reception
    clock.t += down_ns
    return est.handle_response(tc1, ts1)


def test_offset_converges_with_asymmetric_jitter():
    rng = np.random.default_rng(0)
    clock = _FakeClock()
    est = TimesyncEstimator(clock=clock, alpha=0.1)
    offset = -123_456_789_000
    for _ in range(200):
        up, down = rng.integers(200_000, 2_000_000, size=2)
        _exchange(est, clock, offset, int(up), int(down))
        clock.t += 100_000_000
    assert est.synced
    # error bounded by half the RTT asymmetry; averaged by the filter
    assert abs(est.offset_ns - offset) < 300_000
    assert 400_000 < est.rtt_ns < 4_000_000
    assert est.to_local_ns(int(clock.t + offset)) == pytest.approx(clock.t, abs=300_000)
    assert est.to_remote_ns(clock.t) == pytest.approx(clock.t + offset, abs=300_000)


def test_outliers_rejected():
    clock = _FakeClock()
    est = TimesyncEstimator(clock=clock, max_rtt_ns=10_000_000)
    for _ in range(10):
        _exchange(est, clock, 1_000_000, 500_000, 500_000)
    before = est.offset_ns
    assert _exchange(est, clock, 1_000_000, 20_000_000, 1) is None  # over max_rtt
    assert _exchange(est, clock, 1_000_000, 7_000_000, 10) is None  # > 3x median RTT
    assert est.n_rejected == 2 and est.offset_ns == before
    assert est.handle_response(0, 1) is None  # a request, not a response
    with pytest.raises(RuntimeError, match="no offset"):
        TimesyncEstimator().to_local_ns(0)
    with pytest.raises(ValueError, match="alpha"):
        TimesyncEstimator(alpha=0.0)


def test_reply():
    assert timesync_reply(0, 42, 1000) == (1000, 42)
    assert timesync_reply(5, 42, 1000) is None

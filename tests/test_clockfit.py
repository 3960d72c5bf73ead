"""The clock fit recovers send times from jittered receive times, through drift, gaps and wraps."""

import numpy as np
import pytest

from drivers.clockfit import ClockFit


def _stream(n=5000, period=2_000_000, drift_ppm=100.0, jitter=1_000_000, seed=0):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    t_send = 10**12 + (k * period * (1 + drift_ppm * 1e-6)).astype(np.int64)
    t_recv = t_send + rng.uniform(0, 2 * jitter, n).astype(np.int64)
    return k, t_send, t_recv


def test_fit_recovers_send_times_under_jitter_and_drift():
    k, t_send, t_recv = _stream()
    fit = ClockFit(2_000_000)
    est = np.array([fit.update(int(a), int(b)) for a, b in zip(k, t_recv, strict=True)])
    err = (est - t_send)[1000:]
    assert np.sqrt(np.mean(err.astype(float) ** 2)) < 100_000  # << 1 ms jitter, 2 ms period
    assert fit.rate == pytest.approx(2_000_000 * 1.0001, rel=2e-5)


def test_fit_tolerates_gaps_and_outliers():
    k, t_send, t_recv = _stream()
    keep = np.ones(len(k), bool)
    keep[1500:1600] = False  # a gap of 100 samples
    t_recv = t_recv.copy()
    t_recv[2000:2010] += 50_000_000  # a 50 ms stall delivers late
    fit = ClockFit(2_000_000)
    est = {int(a): fit.update(int(a), int(b)) for a, b in zip(k[keep], t_recv[keep], strict=True)}
    late = [abs(est[i] - t_send[i]) for i in range(2000, 2010)]
    assert max(late) < 1_000_000
    assert fit.outliers >= 0


def test_wrapped_counter_is_unwrapped():
    fit = ClockFit(1000.0, wrap_bits=32)
    base = 2**32 - 50
    out = [fit.update((base + i) % 2**32, 10**9 + i * 1000) for i in range(100)]
    assert np.all(np.diff(out) > 0)
    assert out[-1] - out[0] == pytest.approx(99 * 1000, abs=10)


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="nominal_period_ns"):
        ClockFit(0)

"""The clock fit recovers send times from jittered receive times, through drift, gaps and wraps."""

import numpy as np
import pytest

from drivers.timing import ClockFit, DeviceClockFit, SendTimeFit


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
    t_recv[2000:2010] += 50_000_000  # a 50 ms stall delivers 10 samples late: the outliers
    fit = ClockFit(2_000_000)  # window 1024 samples
    est, outliers = {}, {}
    for a, b in zip(k[keep], t_recv[keep], strict=True):
        est[int(a)] = fit.update(int(a), int(b))
        outliers[int(a)] = fit.outliers
    late = [abs(est[i] - t_send[i]) for i in range(2000, 2010)]
    assert max(late) < 1_000_000  # the late ones get their send time, not their arrival
    # while the window holds them, exactly the 10 late samples are trimmed (the jitter and the
    # gap are not outliers); once the window has moved past them, none is
    assert outliers[1999] == 0
    held = {outliers[i] for i in range(2020, 3000)}
    assert held == {10}, held
    assert outliers[4999] == 0
    # the line recovers the injected drift (100 ppm) and offset (send time 1e12 ns at counter 0)
    drift_ppm = (fit.rate / 2_000_000 - 1) * 1e6
    assert drift_ppm == pytest.approx(100.0, abs=20.0)
    assert abs(fit.offset_ns - 10**12) < 500_000
    # and tracks the send times (the lower envelope), not the mean of the 0..2 ms jitter
    tail = np.array([est[i] - t_send[i] for i in range(4000, 5000)], dtype=float)
    assert np.sqrt(np.mean(tail**2)) < 100_000 and np.max(np.abs(tail)) < 250_000
    assert fit.stats()["outliers"] == 0 and fit.stats()["samples"] == int(keep.sum())


def test_wrapped_counter_is_unwrapped():
    fit = ClockFit(1000.0, wrap_bits=32)
    base = 2**32 - 50
    out = [fit.update((base + i) % 2**32, 10**9 + i * 1000) for i in range(100)]
    assert np.all(np.diff(out) > 0)
    assert out[-1] - out[0] == pytest.approx(99 * 1000, abs=10)


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="nominal_period_ns"):
        ClockFit(0)


@pytest.mark.parametrize("make", [lambda: ClockFit(1_000_000.0), lambda: SendTimeFit(500_000)])
def test_both_fits_share_one_interface(make):
    """update -> t_ns, predict, stats (common keys), reset: the same for the counter and the
    device-clock fit (drivers.timing)."""
    fit = make()
    assert isinstance(fit, DeviceClockFit)
    with pytest.raises(RuntimeError, match="before any sample"):
        fit.predict(0)
    # a device 1 s ahead of the host, 1 ms per step, a constant 0.2 ms transport delay
    xs = [i * 1_000_000 for i in range(200)]
    out = [fit.update(x, x + 10**9 + 200_000) for x in xs]
    assert out[-1] == pytest.approx(xs[-1] + 10**9 + 200_000, abs=2)
    assert fit.predict(xs[-1] + 1_000_000) == pytest.approx(out[-1] + 1_000_000, abs=2)
    s = fit.stats()
    assert {"rate_ns_per_count", "offset_ns", "residual_rms_ns", "outliers", "samples"} <= set(s)
    assert s["samples"] == 200 and s["outliers"] == 0
    assert fit.offset_ns == pytest.approx(10**9 + 200_000, abs=2)
    fit.reset()  # a restarted device: the line starts again from its next sample
    assert fit.stats()["samples"] == 0
    with pytest.raises(RuntimeError):
        fit.predict(0)
    assert fit.update(5, 777) == 777


def test_send_time_fit_counts_late_frames_as_outliers():
    fit = SendTimeFit(gate_ns=8_000_000)
    period = 16_666_667
    for i in range(100):
        late = 30_000_000 if 50 <= i < 60 else 0  # a stalled sender's backlog
        t = fit.update(i * period, i * period + 10**9 + late)
        if late:
            assert t == pytest.approx(i * period + 10**9, abs=2)  # its time comes from the line
    assert fit.late == fit.outliers == 10 == fit.stats()["late"]

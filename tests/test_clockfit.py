"""The clock fit recovers send times from jittered receive times, through drift, gaps and wraps."""

import warnings

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from drivers.timing import ClockFit, DeviceClockFit, DeviceTimeCheck, SendTimeFit, line_fit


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


@pytest.mark.parametrize("make", [lambda: ClockFit(1.0), lambda: SendTimeFit(500_000)])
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


def _fit_errors(lag_ns, n=12000, warm=3000, drift_ppm=-300.0, seed=1, **kw):
    """(fitted - send) in ns of samples warm.. of a 500 Hz stream with 0..2 ms jitter, each
    sample from `warm` on received lag_ns(k - warm) later still."""
    rng = np.random.default_rng(seed)
    fit = ClockFit(2_000_000, wrap_bits=32, refit_every=50, **kw)
    err = []
    for k in range(n):
        send = 10**12 + k * 2_000_000 * (1 + drift_ppm * 1e-6)
        recv = send + rng.uniform(0, 2e6) + 100_000 + (lag_ns(k - warm) if k >= warm else 0)
        err.append(fit.update(k, int(recv)) - send)
    return np.array(err[warm:], float), fit


def _stall(dur: int, every: int):
    """A receiver that stops for `dur` samples every `every`: they arrive in one burst."""
    return lambda k: (dur - k % every) * 2_000_000 if k % every < dur else 0


@pytest.mark.parametrize("dur, every", [(100, 1000), (200, 1000), (500, 3000)])
def test_receive_stalls_of_up_to_a_second_leave_the_times_on_the_send_times(dur, every):
    """The stalled samples fill whole bins of the window; those bins lie far above the others
    and are not fitted. A least-squares line, trimmed and lowered to a quantile, was pulled
    4.9, 61 and 225 ms RMS off by these stalls (measured on the earlier fit)."""
    err, fit = _fit_errors(_stall(dur, every))
    assert np.sqrt(np.mean(err**2)) < 300_000, np.percentile(err, (1, 50, 99))
    assert np.max(np.abs(err)) < 1_000_000
    assert fit.held > 0  # while the stall's bins filled half the window, the rate was held


def test_a_sender_that_falls_200ms_behind_for_1_4_s_leaves_the_times_on_the_send_times():
    """A sender starved for a while (the mock rig in a slow spell): its records go out later
    and later, 200 ms behind at worst, then catch up. The earlier fit: 108 ms RMS."""

    def behind(k):
        return min(k % 1500, 500) * 400_000 if k % 1500 < 700 else 0

    err, _ = _fit_errors(behind)
    assert np.sqrt(np.mean(err**2)) < 500_000 and np.max(np.abs(err)) < 2_000_000


def test_two_records_with_a_bogus_counter_do_not_move_the_line():
    """A spoofed or corrupted ft_sequence 5000 ahead, twice, received now: far below the line.
    Each bin (and each chunk of the long-term rate) stands on its third-earliest sample."""

    k, t_send, t_recv = _stream(n=4000, drift_ppm=100.0)
    fit = ClockFit(2_000_000, wrap_bits=32, refit_every=50)
    err = []
    for a, b in zip(k, t_recv, strict=True):
        if a in (2500, 2501):
            fit.update(int(a) + 5000, int(b))  # the bogus ones
        err.append(fit.update(int(a), int(b)) - t_send[a])
    tail = np.array(err[2400:], float)
    assert np.max(np.abs(tail)) < 300_000, np.percentile(tail, (0, 50, 100))


@pytest.mark.parametrize("true_period", [1_000_000, 2_200_000])
def test_a_box_at_another_rate_than_configured_still_gets_its_send_times(true_period):
    """The nominal period only starts the fit: the rate is learned (here 2x and 0.9x the
    configured one)."""
    rng = np.random.default_rng(0)
    fit = ClockFit(2_000_000, wrap_bits=32, refit_every=50)
    err = [fit.update(i, int(i * true_period + rng.uniform(0, 2e6))) - i * true_period
           for i in range(6000)]  # fmt: skip
    assert fit.rate == pytest.approx(true_period, rel=1e-4)
    assert np.sqrt(np.mean(np.square(err[2000:], dtype=float))) < 200_000


def test_the_line_fit_recovers_a_line_and_refuses_x_without_spread():
    x = 1e6 + np.arange(0, 400, 1.0)  # 33 min of records past the window's first
    slope, intercept = line_fit(x, 3.5 + 2_000_000.25 * x)
    assert slope == pytest.approx(2_000_000.25, rel=1e-12) and intercept == pytest.approx(3.5)
    assert line_fit(np.full(5, 7.0), np.arange(5.0)) is None


def test_a_window_of_one_repeated_counter_value_leaves_the_fit_finite_and_silent():
    """Records whose counter stands still (a broken box) give no rate to fit: the long-term rate
    is held, with no warning from a rank-deficient fit."""
    fit = ClockFit(2_000_000, wrap_bits=32, refit_every=8)
    for i in range(200):
        fit.update(i, 10**9 + i * 2_000_000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for j in range(200):
            t = fit.update(199 if j % 50 else 199 + j // 50, 10**9 + (200 + j) * 2_000_000)
    assert np.isfinite(t) and fit.rate == pytest.approx(2_000_000, rel=1e-3)


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=3),
    picks=st.lists(st.integers(0, 2), min_size=2, max_size=150),
)
@example(
    values=[1139075617, 996647381],
    picks=[1, 1, 1, 1, 1, 1, 0, 1, 0, 0, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0, 1],
)  # found by a random search: the fit raised there before
def test_counters_no_box_sends_never_raise_warn_or_leave_int64(values, picks):
    """A broken or spoofed box: a few counter values in any order (standing still, running
    back, jumping by billions). Before, such windows raised LinAlgError in the receive path 22
    times in 3000 random cases; now every record gets a time, within a second of int64's
    reach of its receive time, with no warning."""
    fit = ClockFit(2_000_000, wrap_bits=32, refit_every=16)
    t = 10**9
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for i in picks:
            got = fit.update(values[i % len(values)], t)
            assert isinstance(got, int) and -(2**63) <= got < 2**63
            t += 2_000_000


def test_the_device_time_check_passes_a_clock_refuses_a_jump_and_follows_a_set_clock():
    c = DeviceTimeCheck(1000.0, jump_ns=10_000, confirm=3)
    assert [c.check(i, i * 1000 + 3) for i in range(3)] == [(i * 1000 + 3, False, False)
                                                            for i in range(3)]  # fmt: skip
    assert c.check(3, 10**15) == (3003, True, False)  # predicted from frame 2, not fitted
    assert c.check(4, 4003) == (4003, False, False)  # the stream goes on
    assert c.check(10**12, 5003) == (None, True, False)  # a counter too far to predict from
    set_ = [c.check(i, 10**9 + i * 1000) for i in (5, 6, 7, 8)]  # the clock set 1 s ahead
    assert set_ == [(5003, True, False), (6003, True, False), (10**9 + 7000, True, True),
                    (10**9 + 8000, False, False)]  # fmt: skip

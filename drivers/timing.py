"""Device clocks onto the host clock: the two fits behind one interface.

Every delay between a device and the host is positive: a sample never arrives before it was sent.
So both fits put a line *under* the receive times against the device's own counter or clock, and
that line tracks the send time, the best host-clock estimate of when the device produced the
sample. Gaps need no special case: the line is in device units. The raw receive times are stored
beside the fitted ones, so any fit can be redone offline.

The interface (`DeviceClockFit`), the same for both:

- `update(x, t_recv_ns) -> t_ns`: add one sample (x: the device counter or device time), return
  its fitted host time;
- `predict(x) -> t_ns`: the line at x (RuntimeError before the first sample);
- `stats() -> dict`: `rate_ns_per_count`, `offset_ns`, `residual_rms_ns`, `samples`, `outliers`
  (samples not fitted), and what a fit adds;
- `reset()`: start over (a restarted device); `rate` (host ns per device unit), `offset_ns`.

The fits:

- `ClockFit(nominal_period_ns, wrap_bits=...)`: a counter that steps once per sample (Net F/T
  `ft_sequence`, 32-bit, unwrapped). Over a sliding window, refitted every few samples: the
  window in 32 bins of consecutive samples; each bin's third-earliest sample (one or two
  records with a bogus counter cannot stand for a bin) on a lower convex hull; the bins far
  above it (a stall or a slow spell makes whole bins late) are left out; a least-squares line
  over the rest with outliers trimmed by a MAD rule, lowered to a low quantile of the residuals
  (the lower envelope), as Lab Streaming Layer does. Without the late bins left out, a 400 ms
  receive stall every 2 s pulled the line 61 ms RMS off the send times.
- `SendTimeFit(gate_ns)`: a device clock in ns (OCT `t_device_ns`). The edge of the lower convex
  hull of the on-time samples (Moon, Skelly and Towsley's linear programme for one-way delays):
  not pulled up however many samples arrive late. Samples more than `gate_ns` above the recent
  lower envelope of t_recv - t_device were sent late and are not fitted (`late`); one far below it
  shows that the earlier ones were late, and the fit restarts from the recent on-time samples.
"""

from __future__ import annotations

from collections import deque

import numpy as np

# np.median (each refit) imports numpy.ma on its first call: 16 ms on a quiet machine, holding
# the import lock and the GIL, inside the receive thread that carries the force-limit check,
# seconds into a stream. Imported here, when the driver is imported, instead.
import numpy.ma  # noqa: F401

LATE_BIN_NS = 10_000_000  # ClockFit: a bin this far above the envelope is late, whatever the jitter
# ClockFit: the host ns per count a counter can have, as fractions of the nominal period. The
# Net F/T's ft_sequence counts internal samples (up to ~8 kHz) while records come at the RDT rate
# (down to 1 Hz), so a count may be much shorter than a record; a count longer than 16 records,
# zero, negative or NaN is bogus counters (a broken or spoofed box).
RATE_MIN, RATE_MAX = 1e-4, 16.0


class DeviceClockFit:
    """The line t_ns = t0 + intercept + slope * (x - x0), shared by the fits; one thread."""

    def __init__(self, slope: float):
        self._initial_slope = float(slope)
        self.reset()

    def reset(self) -> None:
        """Forget every sample: the next one starts the line again."""
        self._x0: int | None = None  # reference point: keeps the float arithmetic exact enough
        self._t0 = 0
        self._slope = self._initial_slope
        self._intercept = 0.0  # ns relative to _t0 at x = _x0
        self.residual_rms_ns = 0.0
        self.outliers = 0
        self.samples = 0

    def update(self, x: int, t_recv_ns: int) -> int:  # pragma: no cover - each fit has its own
        raise NotImplementedError

    def predict(self, x: int) -> int:
        """Fitted host time (ns) for a device counter or time."""
        return self._line(int(x))

    def _line(self, x: int) -> int:
        if self._x0 is None:
            raise RuntimeError(f"{type(self).__name__}.predict before any sample")
        return self._t0 + int(round(self._intercept + self._slope * (x - self._x0)))

    @property
    def rate(self) -> float:
        """Fitted host ns per device unit (count or ns)."""
        return self._slope

    @property
    def offset_ns(self) -> int:
        """Fitted host time of device value 0."""
        return self.predict(0) if self._x0 is not None else 0

    def stats(self) -> dict:
        return {
            "rate_ns_per_count": self.rate,
            "offset_ns": self.offset_ns,
            "residual_rms_ns": self.residual_rms_ns,
            "outliers": self.outliers,
            "samples": self.samples,
        }


def line_fit(x: np.ndarray, t: np.ndarray) -> tuple[float, float] | None:
    """Least-squares slope and intercept of t on x, with x centred (ft_sequence runs to 2**32 and
    beyond: uncentred, a window's columns are nearly collinear); None when x does not spread."""
    mx = float(x.mean())
    dx = x - mx
    sxx = float(dx @ dx)
    if not sxx > 0.0:
        return None
    slope = float(dx @ (t - t.mean())) / sxx
    return slope, float(t.mean()) - slope * mx


def hull_edge_slope(xs: list, ys: list, mid: float, default: float) -> float:
    """The slope of the lower convex hull's edge over x = mid (points in ascending x): the line
    under every point that the earliest ones hold up, as a linear programme for one-way delays
    finds it; `default` when the points give no edge."""
    hull: list[int] = []
    for i in range(len(xs)):
        while len(hull) >= 2:
            j, k = hull[-2], hull[-1]
            # drop k when it lies on or above the line from j to i
            if (ys[k] - ys[j]) * (xs[i] - xs[j]) >= (ys[i] - ys[j]) * (xs[k] - xs[j]):
                hull.pop()
            else:
                break
        hull.append(i)
    for j, k in zip(hull, hull[1:], strict=False):
        if xs[k] >= mid or k == hull[-1]:
            return (ys[k] - ys[j]) / (xs[k] - xs[j]) if xs[k] > xs[j] else default
    return default


class ClockFit(DeviceClockFit):
    """Fitted host time (ns) for device counter values; one instance per stream, one thread.

    nominal_period_ns: expected host ns per counter step, used until two samples exist.
    window: samples the line is fitted over (covers drift: 100 ppm over 2 s is 0.2 ms).
    bins: the window's bins of consecutive samples. Each bin's `confirm`-th earliest sample
    against the long-term rate (below) gives its height; a bin more than a gate above the lowest
    is late and not fitted (the gate: 4x the bins' lower-quartile height, at least two periods,
    at most LATE_BIN_NS). Least squares over the on-time bins when they span half the window; else the
    long-term rate, the offset from the on-time samples (`held` counts those refits).
    history: refits whose chunk of new samples (its `confirm`-th earliest) is kept for the
    long-term rate: the edge of their lower convex hull over the middle, so a slow spell of
    seconds (most of a window late) is a bump above that hull, not a rate.
    envelope_quantile: residual quantile the line is lowered to (0.5 = plain least squares).
    outlier_mads: within the on-time bins, a residual further than this many MADs from the
    median is not fitted either; `outliers` counts the samples the latest refit left out.
    wrap_bits: counter width; a wrapped counter is unwrapped (Net F/T sequences are 32-bit).
    """

    def __init__(
        self,
        nominal_period_ns: float,
        *,
        window: int = 1024,
        refit_every: int = 16,
        bins: int = 32,
        confirm: int = 3,
        history: int = 600,
        band_ppm: float = 300.0,
        envelope_quantile: float = 0.02,
        outlier_mads: float = 5.0,
        wrap_bits: int | None = None,
    ):
        if nominal_period_ns <= 0:
            raise ValueError(f"nominal_period_ns = {nominal_period_ns}: must be > 0")
        if window < 8:
            raise ValueError(f"window = {window}: must be >= 8")
        self.nominal_period_ns = float(nominal_period_ns)
        self.window = int(window)
        self.refit_every = refit_every
        self.bins = max(2, int(bins))
        self.confirm = max(1, int(confirm))
        self.history = max(2, int(history))
        self.band_ppm = float(band_ppm)
        self.envelope_quantile = envelope_quantile
        self.outlier_mads = outlier_mads
        self._wrap = None if wrap_bits is None else 1 << wrap_bits
        super().__init__(self.nominal_period_ns)

    def reset(self) -> None:
        super().reset()
        self._last_raw: int | None = None
        self._unwrapped = 0
        self._x: deque[int] = deque(maxlen=self.window)
        self._t: deque[int] = deque(maxlen=self.window)
        self._since_fit = 0
        self._chunks: deque[tuple[float, float]] = deque(maxlen=self.history)
        self._long_slope = self.nominal_period_ns
        self._chunk_n = 0
        self.held = 0  # refits that held the long-term rate (on-time bins under half a window)

    def unwrap(self, raw: int) -> int:
        if self._wrap is None:
            return raw
        if self._last_raw is None:
            self._unwrapped = raw
        else:
            step = (raw - self._last_raw) % self._wrap
            if step >= self._wrap // 2:
                step -= self._wrap
            self._unwrapped += step
        self._last_raw = raw
        return self._unwrapped

    def update(self, counter: int, t_recv_ns: int) -> int:
        """Add one sample and return its fitted host time in ns."""
        x = self.unwrap(int(counter))
        t = int(t_recv_ns)
        if self._x0 is None:
            self._x0, self._t0 = x, t
        xs = self._x
        xs.append(x)
        self._t.append(t)
        self.samples += 1
        self._since_fit += 1
        if len(xs) >= 2 and (self._since_fit >= self.refit_every or len(xs) < 64):
            self._refit()
        # the line, inline (this runs in the Net F/T receive path for every record)
        return self._t0 + int(round(self._intercept + self._slope * (x - self._x0)))

    def predict(self, counter: int) -> int:
        """Fitted host time for a counter value (unwrapped against the latest sample)."""
        x = int(counter)
        if self._wrap is not None and self._last_raw is not None:
            step = (x - self._last_raw) % self._wrap
            if step >= self._wrap // 2:
                step -= self._wrap
            x = self._unwrapped + step
        return self._line(x)

    @property
    def offset_ns(self) -> int:
        """Fitted host time of counter value 0 (unwrapped)."""
        return self._line(0) if self._x0 is not None else 0

    def stats(self) -> dict:
        return {**super().stats(), "held": self.held}

    def _earliest(self, x: np.ndarray, t: np.ndarray, slope: float) -> int:
        """Index of the confirm-th earliest sample against `slope` (one or two records with a
        bogus counter cannot stand for a chunk)."""
        m = min(self.confirm, len(x)) - 1
        return int(np.argpartition(t - slope * x, m)[m])

    def _learn_rate(self, x: np.ndarray, t: np.ndarray, new: int) -> None:
        """Keep the chunk of the `new` newest samples, refit the long-term rate."""
        cx, ct = x[-new:], t[-new:]
        i = self._earliest(cx, ct, self._long_slope)
        self._chunks.append((float(cx[i]) + self._x0, float(ct[i]) + self._t0))
        self._chunk_n += 1
        # the hull over seconds of chunks moves little from one chunk to the next: refitted at
        # every 8th once it holds 64 (its ~0.6 ms of Python stays out of most refits)
        if len(self._chunks) >= 2 and (len(self._chunks) < 64 or self._chunk_n % 8 == 0):
            pts = sorted(self._chunks)
            xs, ys = [a - pts[0][0] for a, _ in pts], [b - pts[0][1] for _, b in pts]
            self._long_slope = hull_edge_slope(xs, ys, sum(xs) / len(xs), self._long_slope)

    def _on_time(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The samples of the window's on-time bins (see the class)."""
        nb = max(2, min(self.bins, len(x) // (2 * self.confirm)))
        size = len(x) // nb
        first = len(x) - nb * size  # the newest samples fill whole bins; the oldest few join
        bx, bt = x[first:].reshape(nb, size), t[first:].reshape(nb, size)  # the first bin
        m = min(self.confirm, size) - 1
        height = np.partition(bt - self._long_slope * bx, m, axis=1)[:, m]
        height -= height.min()
        spread = float(np.quantile(height, 0.25))  # the on-time bins' own, however many are late
        gate = min(max(2.0 * self.nominal_period_ns, 4.0 * spread), LATE_BIN_NS)
        on = np.repeat(height <= gate, size)
        return np.concatenate([np.full(first, bool(on[0])), on])

    def _refit(self) -> None:
        new, self._since_fit = self._since_fit, 0
        x = np.fromiter(self._x, dtype=np.int64, count=len(self._x)) - self._x0
        t = (np.fromiter(self._t, dtype=np.int64, count=len(self._t)) - self._t0).astype(float)
        xf = x.astype(float)
        if xf.max() == xf.min():
            return
        if len(xf) < 64:  # while the window fills, its own least squares is the rate
            self._long_slope = line_fit(xf, t)[0]  # xf spreads: checked above
        else:
            self._learn_rate(xf, t, max(1, min(new, len(xf))))
        lo, hi = self.nominal_period_ns * RATE_MIN, self.nominal_period_ns * RATE_MAX
        r = self._long_slope
        if not lo <= r <= hi:  # bogus counters (a NaN fails too): no clock runs back
            self._long_slope = min(max(r, lo), hi) if r > 0 else self.nominal_period_ns
        on = self._on_time(xf, t)
        hold = bool((np.ptp(xf[on]) if on.any() else 0.0) < 0.5 * np.ptp(xf)) and len(xf) >= 64
        keep = on.copy()
        for _ in range(2):  # outliers within the on-time bins trimmed by MAD
            if not hold:
                fit = line_fit(xf[keep], t[keep])
                # no spread to fit, or a rate off the long-term one by more than a clock drifts
                # in seconds (late samples within the on-time bins pulled it): held
                hold = fit is None
                if fit is not None:
                    slope, intercept = fit
                    hold = not (
                        abs(slope - self._long_slope)
                        <= self.band_ppm * 1e-6 * abs(self._long_slope)
                    )
            if hold:
                slope = self._long_slope
                intercept = float(np.median(t[keep] - slope * xf[keep]))
            res = t - (intercept + slope * xf)
            med = np.median(res[keep])
            mad = 1.4826 * np.median(np.abs(res[keep] - med)) + 1.0
            new_keep = on & (np.abs(res - med) <= self.outlier_mads * mad)
            if new_keep.sum() < 2 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        self.held += int(hold)
        self.outliers = int((~keep).sum())
        res = t - (intercept + slope * xf)
        inl = res[keep]
        self.residual_rms_ns = float(np.sqrt(np.mean((inl - inl.mean()) ** 2)))
        if 0.0 < self.envelope_quantile < 0.5 and len(inl) >= 32:  # lowered to the envelope
            intercept += float(np.quantile(inl, self.envelope_quantile))
        else:
            intercept += float(inl.mean())
        if np.isfinite(slope) and np.isfinite(intercept):  # else the last line stays
            self._slope, self._intercept = float(slope), float(intercept)


class SendTimeFit(DeviceClockFit):
    """The send-time line of a frame stream: under every on-time frame's receive time.

    Every delay is positive, so the line that lies below all (t_device, t_recv) points and
    touches the earliest ones is the send time as a function of the device time: the edge of the
    points' lower convex hull over their mean device time. Unlike a quantile of residuals, it is
    not pulled up when most frames arrive late (a sender or a receiver starved in a busy process):
    the few on-time frames define it. The slope is kept within `max_ppm` of 1 (clocks of the same
    kind). `late` (= `outliers`): frames above the gate, not fitted; `restarts`: fits restarted
    by a frame far below the envelope.
    """

    def __init__(
        self,
        gate_ns: int,
        window: int = 120,
        keep: int = 600,
        max_ppm: float = 1000.0,
        refit_every: int = 8,
    ):
        self.gate_ns = int(gate_ns)
        self.refit_every = int(refit_every)
        self.max_ppm = float(max_ppm)
        self._window = int(window)
        self._keep = int(keep)
        super().__init__(1.0)

    def reset(self) -> None:
        super().reset()
        self._since = 0
        self._d: deque[int] = deque(maxlen=self._window)
        self._recent: deque[tuple[int, int]] = deque(maxlen=self._keep)
        self._pts: deque[tuple[int, int]] = deque(maxlen=self._keep)  # on-time (fitted) frames
        self.restarts = 0

    @property
    def late(self) -> int:
        return self.outliers

    def update(self, t_device_ns: int, t_recv_ns: int) -> int:
        """Add one frame; its fitted send time (ns)."""
        self.samples += 1
        d = t_recv_ns - t_device_ns
        self._recent.append((t_device_ns, t_recv_ns))
        floor = min(self._d) if self._d else None
        self._d.append(d)
        if floor is None or d < floor - self.gate_ns:
            if floor is not None:
                self.restarts += 1
            self._pts = deque(
                ((td, tr) for td, tr in self._recent if tr - td - d <= self.gate_ns),
                maxlen=self._pts.maxlen,
            )
            self._refit()
        elif d - floor > self.gate_ns:
            self.outliers += 1
        else:
            self._pts.append((t_device_ns, t_recv_ns))
            self._since += 1
            # refit at once when a frame lies below the line (the line must stay under every
            # point), while the window fills, and every few frames (the oldest points leave it)
            if (
                t_recv_ns < self._line(t_device_ns)
                or len(self._pts) < 32
                or self._since >= self.refit_every
            ):
                self._refit()
        return self._line(t_device_ns)

    def _refit(self) -> None:
        self._since = 0
        pts = self._pts
        self._x0, self._t0 = pts[0]
        xs = [td - self._x0 for td, _ in pts]
        ys = [tr - self._t0 for _, tr in pts]
        lo, hi = 1.0 - self.max_ppm * 1e-6, 1.0 + self.max_ppm * 1e-6
        slope = self._slope if lo <= self._slope <= hi else 1.0
        if len(xs) >= 2:
            slope = hull_edge_slope(xs, ys, sum(xs) / len(xs), slope)
        slope = min(max(slope, lo), hi)
        self._slope = slope
        self._intercept = min(y - slope * x for x, y in zip(xs, ys, strict=True))

    def stats(self) -> dict:
        res = [tr - self._line(td) for td, tr in self._pts]
        mean = sum(res) / len(res) if res else 0.0
        self.residual_rms_ns = (sum((r - mean) ** 2 for r in res) / len(res)) ** 0.5 if res else 0.0
        return {
            **super().stats(),
            "fitted": len(self._pts),
            "late": self.late,
            "restarts": self.restarts,
        }


class DeviceTimeCheck:
    """Keeps device times that no clock can give out of a fit: a frame whose device time is more
    than `jump_ns` from what the last accepted frame and the frame counter predict (at the
    nominal period) is a fault, not fitted, and timed at the predicted device time. `confirm`
    faulty frames in a row that agree among themselves are a clock that was really set: the
    check follows them (`resync` True, the fit must start over). One crafted or corrupted
    header can then not put every later frame's time off by years (int64 wraps there)."""

    def __init__(self, period_ns: float, jump_ns: int = 1_000_000_000, confirm: int = 3):
        self.period_ns = float(period_ns)
        self.jump_ns = int(jump_ns)
        self.confirm = max(1, int(confirm))
        self.reset()

    def reset(self) -> None:
        self._last: tuple[int, int] | None = None  # (counter, device time) last accepted
        self._candidate: list[tuple[int, int]] = []

    def _predict(self, ref: tuple[int, int], counter: int) -> int:
        return ref[1] + int(round((counter - ref[0]) * self.period_ns))

    def check(self, counter: int, t_device_ns: int) -> tuple[int | None, bool, bool]:
        """(device time, fault, resync) for one frame: on a fault (not a resync) the predicted
        device time, not to be fitted, or None where the counter jumped too far to predict."""
        if self._last is None:
            self._last = (counter, t_device_ns)
            return t_device_ns, False, False
        expected = self._predict(self._last, counter)
        if abs(t_device_ns - expected) <= self.jump_ns:
            self._last, self._candidate = (counter, t_device_ns), []
            return t_device_ns, False, False
        cand = self._candidate
        if cand and abs(t_device_ns - self._predict(cand[-1], counter)) > self.jump_ns:
            cand.clear()  # not even consistent with the last faulty one
        cand.append((counter, t_device_ns))
        if len(cand) >= self.confirm:  # a clock that was set: follow it
            self._last, self._candidate = (counter, t_device_ns), []
            return t_device_ns, True, True
        if abs(expected - self._last[1]) > self.jump_ns:
            return None, True, False
        return expected, True, False


__all__ = [
    "ClockFit",
    "DeviceClockFit",
    "DeviceTimeCheck",
    "SendTimeFit",
    "hull_edge_slope",
    "line_fit",
]

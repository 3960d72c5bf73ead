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
  `ft_sequence`, 32-bit, unwrapped). A least-squares line over a sliding window, refitted every
  few samples with outliers (stalls, bursts) trimmed by a MAD rule, then lowered to a low quantile
  of the residuals (the lower envelope), as Lab Streaming Layer does.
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


class ClockFit(DeviceClockFit):
    """Fitted host time (ns) for device counter values; one instance per stream, one thread.

    nominal_period_ns: expected host ns per counter step, used until two samples exist.
    window: samples the line is fitted over (covers drift: 100 ppm over 2 s is 0.2 ms).
    envelope_quantile: residual quantile the line is lowered to (0.5 = plain least squares).
    outlier_mads: a residual further than this many MADs from the median is not fitted; the
    latest refit's count of them is `outliers`.
    wrap_bits: counter width; a wrapped counter is unwrapped (Net F/T sequences are 32-bit).
    """

    def __init__(
        self,
        nominal_period_ns: float,
        *,
        window: int = 1024,
        refit_every: int = 16,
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

    def _refit(self) -> None:
        self._since_fit = 0
        x = np.fromiter(self._x, dtype=np.int64, count=len(self._x)) - self._x0
        t = (np.fromiter(self._t, dtype=np.int64, count=len(self._t)) - self._t0).astype(float)
        xf = x.astype(float)
        if xf[-1] == xf[0]:
            return
        keep = np.ones(len(xf), dtype=bool)
        for _ in range(2):
            slope, intercept = np.polyfit(xf[keep], t[keep], 1)
            res = t - (intercept + slope * xf)
            med = np.median(res[keep])
            mad = 1.4826 * np.median(np.abs(res[keep] - med)) + 1.0
            new_keep = np.abs(res - med) <= self.outlier_mads * mad
            if new_keep.sum() < 2 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        self.outliers = int((~keep).sum())
        res = t - (intercept + slope * xf)
        inl = res[keep]
        self.residual_rms_ns = float(np.sqrt(np.mean((inl - inl.mean()) ** 2)))
        if 0.0 < self.envelope_quantile < 0.5 and len(inl) >= 32:
            intercept += float(np.quantile(inl, self.envelope_quantile))
        else:
            intercept += float(inl.mean())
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
        hull: list[int] = []  # indices of the lower convex hull (xs ascending)
        for i in range(len(xs)):
            while len(hull) >= 2:
                j, k = hull[-2], hull[-1]
                # drop k when it lies on or above the line from j to i
                if (ys[k] - ys[j]) * (xs[i] - xs[j]) >= (ys[i] - ys[j]) * (xs[k] - xs[j]):
                    hull.pop()
                else:
                    break
            hull.append(i)
        if len(hull) >= 2:
            mean_x = sum(xs) / len(xs)
            for j, k in zip(hull, hull[1:], strict=False):
                if xs[k] >= mean_x or k == hull[-1]:
                    if xs[k] > xs[j]:
                        slope = (ys[k] - ys[j]) / (xs[k] - xs[j])
                    break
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


__all__ = ["ClockFit", "DeviceClockFit", "SendTimeFit"]

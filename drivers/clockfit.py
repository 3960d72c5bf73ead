"""Online mapping of a device's counter (or clock) onto the host's monotonic clock.

Receive times carry transport jitter, and every delay is positive: a packet never arrives before
it was sent. So the fit is a least-squares line of receive time against the device counter over a
sliding window, refitted every few samples with outliers (stalls, bursts) trimmed by a MAD rule,
and then lowered to the window's lower envelope of residuals: the line then tracks the *send* time,
which is the best host-clock estimate of when the device produced the sample. Gaps in the counter
need no special case: the line is in counter units. This is the kind of model Lab Streaming Layer
uses; the raw receive times are always stored too, so any fit can be redone offline.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ClockFit:
    """Fitted host time (ns) for device counter values; one instance per stream, one thread.

    nominal_period_ns: expected host ns per counter step, used until two samples exist.
    window: samples the line is fitted over (covers drift: 100 ppm over 2 s is 0.2 ms).
    envelope_quantile: residual quantile the line is lowered to (0.5 = plain least squares).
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
        self.refit_every = refit_every
        self.envelope_quantile = envelope_quantile
        self.outlier_mads = outlier_mads
        self._wrap = None if wrap_bits is None else 1 << wrap_bits
        self._last_raw: int | None = None
        self._unwrapped = 0
        self._x: deque[int] = deque(maxlen=window)
        self._t: deque[int] = deque(maxlen=window)
        self._x0: int | None = None  # reference point keeps the float arithmetic exact enough
        self._t0 = 0
        self._slope = self.nominal_period_ns
        self._intercept = 0.0  # ns relative to _t0 at x = _x0
        self._since_fit = 0
        self.residual_rms_ns = 0.0
        self.outliers = 0
        self.samples = 0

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
        if self._x0 is None:
            self._x0, self._t0 = x, int(t_recv_ns)
        self._x.append(x)
        self._t.append(int(t_recv_ns))
        self.samples += 1
        self._since_fit += 1
        if len(self._x) >= 2 and (self._since_fit >= self.refit_every or len(self._x) < 64):
            self._refit()
        return self._predict(x)

    def predict(self, counter: int) -> int:
        """Fitted host time for a counter value (unwrapped against the latest sample)."""
        x = int(counter)
        if self._wrap is not None and self._last_raw is not None:
            step = (x - self._last_raw) % self._wrap
            if step >= self._wrap // 2:
                step -= self._wrap
            x = self._unwrapped + step
        return self._predict(x)

    def _predict(self, x: int) -> int:
        if self._x0 is None:
            raise RuntimeError("ClockFit.predict before any sample")
        return self._t0 + int(round(self._intercept + self._slope * (x - self._x0)))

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

    @property
    def rate(self) -> float:
        """Fitted host ns per counter step."""
        return self._slope

    @property
    def offset_ns(self) -> int:
        """Fitted host time of counter value 0 (unwrapped)."""
        return self._predict(0) if self._x0 is not None else 0

    def stats(self) -> dict:
        return {
            "rate_ns_per_count": self.rate,
            "offset_ns": self.offset_ns,
            "residual_rms_ns": self.residual_rms_ns,
            "outliers": self.outliers,
            "samples": self.samples,
        }

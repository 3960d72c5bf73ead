"""Force labels for OCT volumes (docs/design.md, Frames and the tip transform).

A volume's label is the tip-frame force linearly interpolated at the volume's de-jittered time
between the two wrench samples that bracket it (by their de-jittered `t_ns`). When those samples
are more than two wrench periods apart (a gap, a stall, the stream's start or end) the label is
invalid: its force is NaN and `valid` is False, so nothing downstream can train on an invented
value.

    label_volumes(vol_t_ns, wrench_t_ns, tip_force, period_ns) -> (force_mag, force_vec, valid)
    Labeler(period_ns, latency_ns)  online: add_wrench, add_volume(t_ns, payload), ready(now_ns),
        finish() -> [(payload, force_mag, force_vec, valid), ...] in volume order
"""

from __future__ import annotations

import bisect
from collections import deque
from typing import Any

import numpy as np

MAX_GAP_PERIODS = 2.0


def label_volumes(
    vol_t_ns, wrench_t_ns, tip_force, period_ns: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised labels: float32 (N,) magnitudes, float32 (N, 3) vectors, bool (N,) valid.

    period_ns: the wrench stream's nominal period; None takes the median spacing of the samples.
    Wrench samples need not be sorted (reordered packets are sorted here).
    """
    v = np.asarray(vol_t_ns, dtype=np.int64).reshape(-1)
    t = np.asarray(wrench_t_ns, dtype=np.int64).reshape(-1)
    f = np.asarray(tip_force, dtype=np.float64)
    if f.shape != (len(t), 3):
        raise ValueError(
            f"tip_force has shape {f.shape}, expected ({len(t)}, 3) to match wrench_t_ns"
        )
    n = len(v)
    mag = np.full(n, np.nan, np.float32)
    vec = np.full((n, 3), np.nan, np.float32)
    valid = np.zeros(n, bool)
    if len(t) == 0 or n == 0:
        return mag, vec, valid
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, f = t[order], f[order]
    if period_ns is None:
        if len(t) < 2:
            return mag, vec, valid
        period_ns = float(np.median(np.diff(t)))
    hi = np.searchsorted(t, v, side="left")
    exact = (hi < len(t)) & (t[np.minimum(hi, len(t) - 1)] == v)
    lo = np.where(exact, hi, hi - 1)
    ok = (lo >= 0) & (hi < len(t))
    lo_c, hi_c = np.clip(lo, 0, len(t) - 1), np.clip(hi, 0, len(t) - 1)
    span = (t[hi_c] - t[lo_c]).astype(np.float64)
    ok &= span <= MAX_GAP_PERIODS * period_ns
    w = np.where(span > 0, (v - t[lo_c]) / np.where(span > 0, span, 1.0), 0.0)
    interp = f[lo_c] + w[:, None] * (f[hi_c] - f[lo_c])
    vec[ok] = interp[ok]
    mag[ok] = np.linalg.norm(interp[ok], axis=1)
    valid[:] = ok
    return mag, vec, valid


class Labeler:
    """Online labels: a volume is labelled once the wrench stream has passed its time.

    A volume waits until a wrench sample at or after its time has arrived, or until the host clock
    is more than two periods plus `latency_ns` past it (no later sample can then make it valid;
    it is labelled with what there is, i.e. invalid). Labels come out in volume order, so a writer
    can append /label/* in step with /oct/*. One thread.
    """

    def __init__(self, period_ns: float, latency_ns: int = 50_000_000, keep: int = 4096):
        if period_ns <= 0:
            raise ValueError(f"period_ns = {period_ns}: must be > 0")
        self.period_ns = float(period_ns)
        self.latency_ns = int(latency_ns)
        self._t: list[int] = []
        self._f: list[np.ndarray] = []
        self._keep = keep
        self._pending: deque[tuple[int, Any]] = deque()

    def add_wrench(self, t_ns: int, tip_force) -> None:
        t_ns = int(t_ns)
        f = np.asarray(tip_force, dtype=np.float64).reshape(3)
        if not self._t or t_ns >= self._t[-1]:
            self._t.append(t_ns)
            self._f.append(f)
        else:  # reordered sample: keep the list sorted
            i = bisect.bisect_right(self._t, t_ns)
            self._t.insert(i, t_ns)
            self._f.insert(i, f)

    def add_volume(self, t_ns: int, payload: Any = None) -> None:
        self._pending.append((int(t_ns), payload))

    @property
    def pending(self) -> int:
        return len(self._pending)

    def _decidable(self, t_ns: int, now_ns: int | None) -> bool:
        if self._t and self._t[-1] >= t_ns:
            return True
        limit = t_ns + MAX_GAP_PERIODS * self.period_ns + self.latency_ns
        return now_ns is not None and now_ns > limit

    def ready(self, now_ns: int | None = None) -> list[tuple[Any, float, np.ndarray, bool]]:
        """Labels for the volumes that can be decided now, oldest first."""
        take: list[tuple[int, Any]] = []
        while self._pending and self._decidable(self._pending[0][0], now_ns):
            take.append(self._pending.popleft())
        out = self._label(take)
        self._prune()
        return out

    def finish(self) -> list[tuple[Any, float, np.ndarray, bool]]:
        """Labels for every volume still waiting (end of the experiment)."""
        take = list(self._pending)
        self._pending.clear()
        return self._label(take)

    def _label(self, take: list[tuple[int, Any]]) -> list[tuple[Any, float, np.ndarray, bool]]:
        if not take:
            return []
        vt = np.array([t for t, _ in take], np.int64)
        wt = np.array(self._t, np.int64)
        wf = np.array(self._f, np.float64).reshape(-1, 3)
        mag, vec, valid = label_volumes(vt, wt, wf, self.period_ns)
        return [(p, float(mag[i]), vec[i], bool(valid[i])) for i, (_, p) in enumerate(take)]

    def _prune(self) -> None:
        """Drop samples no waiting (or future) volume can need, keeping a margin."""
        if len(self._t) <= 2 * self._keep:
            return
        oldest = self._pending[0][0] if self._pending else self._t[-1]
        cut = bisect.bisect_left(self._t, oldest) - 2
        cut = min(cut, len(self._t) - self._keep)
        if cut > 0:
            del self._t[:cut]
            del self._f[:cut]

"""The paper's needle motions (sinusoid, seeded cubic spline) and a drift-free executor.

A trajectory is a depth profile d(t) along the needle axis, applied to a start pose: the platform
moves by d * needle_axis in X Y Z, orientation fixed. It is sampled at the command rate, checked
against the workspace, velocity and acceleration limits before anything moves, and streamed as
MOV targets at absolute deadlines (t0 + i * period), so lateness never accumulates.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.hexapod.errors import MotionRefused

AXES = ("X", "Y", "Z", "U", "V", "W")


class TrajectoryError(ValueError):
    """A trajectory that breaks a limit; names the first offending time, axis, value, limit."""

    def __init__(self, what: str, t_s: float, axis: str, value: float, limit: float):
        self.what, self.t_s, self.axis, self.value, self.limit = what, t_s, axis, value, limit
        super().__init__(
            f"trajectory refused: {what} of {axis} = {value:.6g} at t = {t_s:.4f} s "
            f"breaks the limit {limit:.6g}"
        )


@dataclass(frozen=True)
class Limits:
    workspace_min: tuple[float, ...]
    workspace_max: tuple[float, ...]
    max_velocity: float
    max_acceleration: float

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> Limits:
        return cls(
            tuple(section["workspace_min"]),
            tuple(section["workspace_max"]),
            float(section["max_velocity"]),
            float(section["max_acceleration"]),
        )

    def intersect(self, lo: Sequence[float], hi: Sequence[float]) -> Limits:
        """These limits narrowed by the controller's travel range (Hexapod.limits())."""
        return Limits(
            tuple(max(a, b) for a, b in zip(self.workspace_min, lo, strict=True)),
            tuple(min(a, b) for a, b in zip(self.workspace_max, hi, strict=True)),
            self.max_velocity,
            self.max_acceleration,
        )


@dataclass(frozen=True)
class Trajectory:
    t_s: np.ndarray  # (N,) seconds from the start
    poses: np.ndarray  # (N, 6) X Y Z mm, U V W deg
    rate_hz: float
    kind: str
    params: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if len(self.t_s) else 0.0

    def to_json(self) -> str:
        """The description stored in experiment files (parameters, not samples)."""
        return json.dumps({"kind": self.kind, "rate_hz": self.rate_hz, **self.params})


def _unit(axis: Sequence[float]) -> np.ndarray:
    a = np.asarray(axis, float)
    n = float(np.linalg.norm(a))
    if a.shape != (3,) or not n > 0:
        raise ValueError(f"needle_axis must be 3 values with a non-zero length, got {axis!r}")
    return a / n


def _samples(duration_s: float, rate_hz: float) -> np.ndarray:
    if not duration_s > 0 or not rate_hz > 0:
        raise ValueError(f"duration_s ({duration_s}) and rate_hz ({rate_hz}) must be > 0")
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    return np.arange(n) / rate_hz


def along_needle(
    start: Sequence[float], needle_axis: Sequence[float], depth: np.ndarray
) -> np.ndarray:
    """(N, 6) poses: start + depth * needle_axis in X Y Z."""
    poses = np.tile(np.asarray(start, float), (len(depth), 1))
    poses[:, :3] += depth[:, None] * _unit(needle_axis)[None, :]
    return poses


def sine(
    start: Sequence[float],
    needle_axis: Sequence[float],
    *,
    amplitude_mm: float,
    freq_hz: float,
    duration_s: float,
    rate_hz: float,
    offset_mm: float = 0.0,
    phase_rad: float = 0.0,
) -> Trajectory:
    """d(t) = offset + amplitude * sin(2 pi f t + phase)."""
    t = _samples(duration_s, rate_hz)
    depth = offset_mm + amplitude_mm * np.sin(2 * np.pi * freq_hz * t + phase_rad)
    params = {
        "start": [float(v) for v in start],
        "needle_axis": [float(v) for v in _unit(needle_axis)],
        "amplitude_mm": amplitude_mm,
        "freq_hz": freq_hz,
        "offset_mm": offset_mm,
        "phase_rad": phase_rad,
        "duration_s": duration_s,
    }
    return Trajectory(t, along_needle(start, needle_axis, depth), rate_hz, "sine", params)


def spline(
    start: Sequence[float],
    needle_axis: Sequence[float],
    *,
    d0_mm: float,
    dmax_mm: float,
    knot_s: float,
    duration_s: float,
    rate_hz: float,
    seed: int,
) -> Trajectory:
    """Clamped cubic spline through depths drawn uniformly from [d0, dmax] every knot_s.

    The first knot is d0 (the trajectory starts where the approach left the needle) and the
    ends have zero velocity; the same seed gives the same path.
    """
    from scipy.interpolate import CubicSpline

    if not dmax_mm >= d0_mm:
        raise ValueError(f"dmax_mm ({dmax_mm}) must be >= d0_mm ({d0_mm})")
    if not knot_s > 0:
        raise ValueError(f"knot_s must be > 0, got {knot_s}")
    n_knots = max(2, int(math.ceil(duration_s / knot_s - 1e-9)) + 1)
    knots_t = np.arange(n_knots) * knot_s
    rng = np.random.default_rng(seed)
    depths = rng.uniform(d0_mm, dmax_mm, n_knots)
    depths[0] = d0_mm
    cs = CubicSpline(knots_t, depths, bc_type="clamped")
    t = _samples(duration_s, rate_hz)
    depth = np.clip(cs(t), min(d0_mm, dmax_mm), max(d0_mm, dmax_mm))
    params = {
        "start": [float(v) for v in start],
        "needle_axis": [float(v) for v in _unit(needle_axis)],
        "d0_mm": d0_mm,
        "dmax_mm": dmax_mm,
        "knot_s": knot_s,
        "duration_s": duration_s,
        "seed": seed,
        "knots_mm": [float(v) for v in depths],
    }
    return Trajectory(t, along_needle(start, needle_axis, depth), rate_hz, "spline", params)


def validate(traj: Trajectory, limits: Limits | Mapping[str, Any]) -> None:
    """Refuse a trajectory that leaves the workspace or exceeds velocity or acceleration.

    Velocity and acceleration are finite differences of the samples (what the hexapod is
    actually asked to do). The error names the earliest violation of any kind. `limits` may be
    the [hexapod] config section itself.
    """
    if not isinstance(limits, Limits):
        limits = Limits.from_config(limits)
    p, t = np.asarray(traj.poses, float), np.asarray(traj.t_s, float)
    if p.ndim != 2 or p.shape[1] != 6 or len(t) != len(p) or len(p) == 0:
        raise ValueError(f"trajectory poses must be (N, 6) with N times, got {p.shape}")
    found: list[tuple[float, int, str, float, float]] = []

    def first(bad: np.ndarray, values: np.ndarray, limit: np.ndarray, times: np.ndarray, what):
        idx = np.argwhere(bad)
        if len(idx):
            i, j = idx[np.lexsort((idx[:, 1], idx[:, 0]))][0]
            found.append((float(times[i]), int(j), what, float(values[i, j]), float(limit[j])))

    lo, hi = np.asarray(limits.workspace_min, float), np.asarray(limits.workspace_max, float)
    finite = np.isfinite(p)
    first(~finite, p, np.full(6, np.nan), t, "non-finite position")
    first(finite & (p < lo), p, lo, t, "position (workspace min)")
    first(finite & (p > hi), p, hi, t, "position (workspace max)")
    if len(p) >= 2:
        dt = np.diff(t)[:, None]
        vel = np.diff(p, axis=0) / dt
        vmax = np.full(6, limits.max_velocity)
        first(np.abs(vel) > vmax * (1 + 1e-9), vel, vmax, t[1:], "velocity")
        if len(p) >= 3:
            acc = np.diff(vel, axis=0) / ((dt[1:] + dt[:-1]) / 2)
            amax = np.full(6, limits.max_acceleration)
            first(np.abs(acc) > amax * (1 + 1e-9), acc, amax, t[1:-1], "acceleration")
    if found:
        t_s, j, what, value, limit = min(found, key=lambda f: (f[0], f[1]))
        raise TrajectoryError(what, t_s, AXES[j], value, limit)


@dataclass
class Trace:
    """What was commanded and what was measured, on the host clock."""

    commanded_t_ns: np.ndarray  # (N,) when each MOV was written
    commanded: np.ndarray  # (N, 6)
    measured_t_ns: np.ndarray  # (K,) middle of each POS? exchange
    measured: np.ndarray  # (K, 6)
    status: str  # "complete", "stopped: <reason>" or "aborted: <error>"
    late: int = 0  # commands sent more than one period after their deadline
    max_late_ns: int = 0
    t0_ns: int = 0  # deadline of sample 0
    error: BaseException | None = None


class Executor:
    """Streams a trajectory's MOV targets at absolute deadlines and samples POS? now and then.

    `stop` (a threading.Event or anything with is_set()) is checked before every command; once
    it is set nothing more is sent. The first pose is approached with a plain move and a wait on
    target before the clock starts, so streaming begins where the trajectory does.
    """

    def __init__(
        self,
        hexapod: Any,
        traj: Trajectory,
        rate_hz: float | None = None,
        pose_rate_hz: float = 25.0,
        stop: Any = None,
        approach: bool = True,
        approach_timeout_s: float = 60.0,
    ):
        self.hexapod = hexapod
        self.traj = traj
        self.rate_hz = float(rate_hz or traj.rate_hz)
        self.pose_every = max(1, round(self.rate_hz / pose_rate_hz))
        self.stop = stop if stop is not None else threading.Event()
        self.approach = approach
        self.approach_timeout_s = approach_timeout_s

    def run(self) -> Trace:
        poses = np.asarray(self.traj.poses, float)
        period_ns = int(round(1e9 / self.rate_hz))
        cmd_t = np.zeros(len(poses), np.int64)
        meas_t: list[int] = []
        meas: list[tuple[float, ...]] = []
        late = max_late = 0
        sent = 0
        status = "complete"
        error: BaseException | None = None
        t0 = time.monotonic_ns()
        try:
            if self.approach and not self.stop.is_set():
                self.hexapod.move(poses[0])
                self._wait_on_target()
            t0 = time.monotonic_ns() + period_ns
            for i in range(len(poses)):
                deadline = t0 + i * period_ns
                while (left := deadline - time.monotonic_ns()) > 0:
                    if self.stop.is_set():
                        break
                    time.sleep(min(left, 2_000_000) / 1e9)
                now = time.monotonic_ns()  # read before the check: a sent command predates the trip
                if self.stop.is_set():
                    status = "stopped: stop latch set"
                    break
                lateness = now - deadline
                if lateness > period_ns:
                    late += 1
                max_late = max(max_late, lateness)
                self.hexapod.move(poses[i])
                cmd_t[i] = now
                sent = i + 1
                if i % self.pose_every == 0 and not self.stop.is_set():
                    a = time.monotonic_ns()
                    p = self.hexapod.position()
                    b = time.monotonic_ns()
                    meas_t.append((a + b) // 2)
                    meas.append(tuple(p))
        except MotionRefused:  # the stop came between the check above and the write
            status = "stopped: stop latch set"
        except Exception as e:  # noqa: BLE001 - returned in the trace for the session to record
            status = f"aborted: {e}"
            error = e
        return Trace(
            cmd_t[:sent],
            poses[:sent].copy(),
            np.asarray(meas_t, np.int64),
            np.asarray(meas, float).reshape(-1, 6),
            status,
            late,
            int(max_late),
            t0,
            error,
        )

    def _wait_on_target(self) -> None:
        deadline = time.monotonic() + self.approach_timeout_s
        while not self.stop.is_set():
            if all(self.hexapod.on_target().values()):
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"start pose not reached in {self.approach_timeout_s} s")
            time.sleep(0.01)

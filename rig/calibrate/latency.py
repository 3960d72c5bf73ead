"""`rig calibrate latency`: the OCT's latency offset, from data the stack already has.

In contact, the hexapod drives a slow sine along the needle (the session's own contact search
and trajectory executor); each volume's depth map (the brightest sample of every A-scan: the
surface) gives one number, the mean surface depth, which follows the indentation. The
indentation comes from the hexapod's measured poses (POS?, interpolated by a cubic spline), so
it can be evaluated at any time: for each trial lag tau the volume signal is regressed on a
quadratic of the indentation at (volume time - tau), and the lag with the least residual, refined
by a parabola through the best three (sub-frame: the grid is 1/16 of a frame), is the time by
which the volumes are late against their stamps. The new `[oct] latency_offset_ns` is the old one
minus that lag (drivers.oct adds it to each volume's time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from rig import trajectory as tr
from rig.calibrate.motion import CalibrationError, CalibrationRig, Collector


def surface_depth(volume: np.ndarray) -> float:
    """Mean over the A-scans of the brightest sample's depth index (the surface)."""
    return float(np.argmax(np.asarray(volume), axis=2).mean())


@dataclass
class LagFit:
    lag_s: float  # volumes show the tissue this long before their stamps (with the old offset)
    lags_s: np.ndarray  # the grid searched
    sse: np.ndarray  # residual per lag (relative to the signal's variance)
    r2: float  # fraction of the signal explained at the best lag
    r2_at_zero: float
    n: int


def fit_lag(t_vol_ns, signal, t_pose_ns, travel_mm, max_lag_s: float, frame_s: float) -> LagFit:
    """The lag of the volume signal behind the travel (module docstring)."""
    tv = (np.asarray(t_vol_ns, np.int64) - int(t_pose_ns[0])) * 1e-9
    tp = (np.asarray(t_pose_ns, np.int64) - int(t_pose_ns[0])) * 1e-9
    v = np.asarray(signal, float)
    order = np.argsort(tp)
    tp, sp = tp[order], np.asarray(travel_mm, float)[order]
    keep = np.r_[True, np.diff(tp) > 0]
    spline = CubicSpline(tp[keep], sp[keep])
    inside = (tv > tp[0] + max_lag_s) & (tv < tp[-1] - max_lag_s)
    if inside.sum() < 30:
        raise CalibrationError(
            f"latency: {int(inside.sum())} volumes inside the recorded motion (need 30): a longer "
            "calibrate.latency_duration_s or a smaller calibrate.latency_max_lag_ms"
        )
    tv, v = tv[inside], v[inside]
    var = float(np.sum((v - v.mean()) ** 2))
    if not var > 0:
        raise CalibrationError("latency: the volumes do not change with the motion (flat signal)")
    step = frame_s / 16
    lags = np.arange(-max_lag_s, max_lag_s + step / 2, step)

    def sse(lag: float) -> float:
        d = spline(tv - lag)
        a = np.column_stack([np.ones_like(d), d, d * d])
        coef, *_ = np.linalg.lstsq(a, v, rcond=None)
        r = v - a @ coef
        return float(r @ r) / var

    e = np.array([sse(x) for x in lags])
    i = int(np.argmin(e))
    if i in (0, len(lags) - 1):
        raise CalibrationError(
            f"latency: the best lag is at the edge of +-calibrate.latency_max_lag_ms = "
            f"{max_lag_s * 1e3:g} ms: widen it"
        )
    y0, y1, y2 = e[i - 1], e[i], e[i + 1]
    den = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / den if den > 0 else 0.0
    lag = float(lags[i] + frac * step)
    return LagFit(lag, lags, e, 1.0 - sse(lag), 1.0 - sse(0.0), int(inside.sum()))


@dataclass
class LatencyResult:
    fit: LagFit
    old_offset_ns: int
    new_offset_ns: int
    collector: Collector
    contact: np.ndarray
    extra: dict = field(default_factory=dict)

    def oct_section(self) -> dict:
        return {"latency_offset_ns": int(self.new_offset_ns)}


def calibrate_latency(rig: CalibrationRig) -> LatencyResult:
    """In contact, the sine; the lag of the volumes' surface depth behind the measured travel."""
    cfg, proc = rig.cfg, rig.procedure
    c = cfg["calibrate"]
    amp, depth = float(c["latency_amplitude_mm"]), float(c["latency_depth_mm"])
    if not depth > amp:
        raise CalibrationError(
            f"calibrate.latency_depth_mm = {depth:g}: must be > calibrate.latency_amplitude_mm "
            f"= {amp:g} (the tip must stay in contact through the sine)"
        )
    orient = (0.0, 0.0, 0.0)
    h = float(cfg["session"]["approach_height_mm"])
    above = rig.check_pose(proc.pose_above_point(0, 0, orient, h), "calibrate latency start")
    rig.move(above, "calibrate latency start")
    rig.settle()
    proc.tare(above)
    contact = proc.find_contact(above, orient)
    axis = proc.geometry.needle_world(orient)
    k = proc.depth_scale(orient)
    hx = cfg["hexapod"]
    traj = tr.sine(
        contact, axis, amplitude_mm=k * amp, freq_hz=float(c["latency_freq_hz"]),
        duration_s=float(c["latency_duration_s"]), rate_hz=hx["command_rate_hz"],
        offset_mm=k * depth,
    )  # fmt: skip
    tr.validate(traj, rig.limits)
    speed = np.abs(np.diff(traj.poses, axis=0)).max(initial=0.0) * traj.rate_hz
    rig.hexapod.set_velocity(float(min(hx["max_velocity"], max(0.1, 1.25 * speed))))
    executor = tr.Executor(
        rig.hexapod, traj, hx["command_rate_hz"], hx["pose_rate_hz"], stop=proc.latch,
        approach=True,
    )  # fmt: skip
    rig.log(
        f"calibrate latency: sine {amp:g} mm at {c['latency_freq_hz']:g} Hz around "
        f"{depth:g} mm past contact for {c['latency_duration_s']:g} s"
    )
    with Collector(surface_depth).attached(rig.fanout) as col:
        trace = executor.run()
    if trace.error is not None or proc.latch.is_set():
        raise CalibrationError(f"calibrate latency: the sine ended {trace.status}")
    rig.move(above, "calibrate latency (retract)")
    travel = (trace.measured[:, :3] - contact[:3]) @ axis
    frame_s = 1.0 / float(cfg["oct"]["rate_hz"])
    fit = fit_lag(
        col.volume_t, col.signals, trace.measured_t_ns, travel,
        float(c["latency_max_lag_ms"]) * 1e-3, frame_s,
    )  # fmt: skip
    old = int(cfg["oct"]["latency_offset_ns"])
    new = old - int(round(fit.lag_s * 1e9))
    if not math.isfinite(fit.lag_s):
        raise CalibrationError("latency: no finite lag")
    return LatencyResult(fit, old, new, col, contact)

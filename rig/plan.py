"""Experiment parameters of a session, drawn as the paper varied them (pure, seeded, no I/O).

Per experiment: a new motion along the needle axis (depth 1-3 mm past contact; a sinusoid's
amplitude and frequency, or the cubic spline's random depths in [d0, dmax]), a new tool
orientation and a new lateral offset of the tip relative to the OCT region of interest. Every
draw is checked against the hexapod's velocity and acceleration limits before it is kept, so a
plan never holds a motion the hexapod would refuse. `to_max_depth` is the demo's push: a plan
driven to the deepest point of the range at the fastest allowed sine (`rig session --mock
--demo-stop`, where the mock phantom passes the default force limit).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

KINDS = ("sine", "spline")


@dataclass(frozen=True)
class ExperimentPlan:
    index: int
    kind: str
    duration_s: float
    depth_mm: float  # deepest point past contact
    orientation_deg: tuple[float, float, float]  # U V W of the tool for this experiment
    roi_offset_mm: tuple[float, float]  # lateral tip offset (platform X, Y) against the ROI
    amplitude_mm: float = 0.0  # sine: s(t) = offset + A sin(2 pi f t + phase), s(0) = 0
    frequency_hz: float = 0.0
    offset_mm: float = 0.0
    phase_rad: float = 0.0
    knot_s: float = 0.0  # spline: knots every knot_s, depths in [0, depth_mm] past contact
    spline_seed: int = 0  # rig.trajectory.spline draws the knot depths from it

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["orientation_deg"] = list(self.orientation_deg)
        d["roi_offset_mm"] = list(self.roi_offset_mm)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


def depth_profile(plan: ExperimentPlan, rate_hz: float = 100.0):
    """The plan's motion along the needle from contact: a Trajectory from the origin along -Z
    (rig.trajectory builds the same samples from the real contact pose and axis)."""
    from rig import trajectory as tr

    start, axis = (0.0,) * 6, (0.0, 0.0, -1.0)
    if plan.kind == "sine":
        return tr.sine(
            start, axis, amplitude_mm=plan.amplitude_mm, freq_hz=plan.frequency_hz,
            duration_s=plan.duration_s, rate_hz=rate_hz, offset_mm=plan.offset_mm,
            phase_rad=plan.phase_rad,
        )  # fmt: skip
    return tr.spline(
        start, axis, d0_mm=0.0, dmax_mm=plan.depth_mm, knot_s=plan.knot_s,
        duration_s=plan.duration_s, rate_hz=rate_hz, seed=plan.spline_seed,
    )  # fmt: skip


def peak_rates(plan: ExperimentPlan, rate_hz: float = 100.0) -> tuple[float, float]:
    """(peak |velocity| mm/s, peak |acceleration| mm/s^2) along the needle, as sampled."""
    traj = depth_profile(plan, rate_hz)
    d = -traj.poses[:, 2]
    dt = 1.0 / rate_hz
    v = np.diff(d) / dt
    a = np.diff(v) / dt
    return float(np.max(np.abs(v), initial=0.0)), float(np.max(np.abs(a), initial=0.0))


def _draw_sine(rng: np.random.Generator, s: Mapping, depth: float, v_max: float, a_max: float):
    amplitude = depth / 2.0
    f_lo, f_hi = float(s["sine_freq_min_hz"]), float(s["sine_freq_max_hz"])
    # the highest frequency the hexapod follows at this amplitude (velocity and acceleration)
    f_cap = min(v_max / (2 * math.pi * amplitude), math.sqrt(a_max / amplitude) / (2 * math.pi))
    if f_cap < f_lo:
        raise ValueError(
            f"sine of depth {depth:.3g} mm: even session.sine_freq_min_hz = {f_lo} Hz needs "
            f"{2 * math.pi * f_lo * amplitude:.3g} mm/s, above the hexapod's {v_max:.3g} mm/s"
        )
    f = float(rng.uniform(f_lo, min(f_hi, f_cap)))
    return dict(amplitude_mm=amplitude, frequency_hz=f, offset_mm=amplitude, phase_rad=-math.pi / 2)


def _draw_spline(rng: np.random.Generator, s: Mapping) -> dict:
    return dict(knot_s=float(s["spline_knot_s"]), spline_seed=int(rng.integers(0, 2**31 - 1)))


def plan_experiments(
    session: Mapping[str, Any],
    n: int,
    kind: str,
    duration_s: float,
    seed: int,
    max_velocity: float,
    max_acceleration: float,
    rate_hz: float = 100.0,
) -> list[ExperimentPlan]:
    """n experiments from the [session] section; a spline draw the hexapod cannot follow is
    redrawn (up to 100 times), then refused with the limit it breaks."""
    if kind not in KINDS:
        raise ValueError(f"trajectory {kind!r}: must be one of {', '.join(KINDS)}")
    if n < 1:
        raise ValueError(f"experiments = {n}: must be >= 1")
    if not duration_s > 0:
        raise ValueError(f"duration = {duration_s} s: must be > 0")
    rng = np.random.default_rng(seed)
    v_max, a_max = 0.9 * max_velocity, 0.9 * max_acceleration
    jitter = float(session["orientation_jitter_deg"])
    roi = float(session["roi_jitter_mm"])
    plans = []
    for i in range(n):
        depth = float(rng.uniform(session["depth_min_mm"], session["depth_max_mm"]))
        orient = tuple(float(x) for x in rng.uniform(-jitter, jitter, 3))
        offset = tuple(float(x) for x in rng.uniform(-roi, roi, 2))
        common = dict(
            index=i,
            kind=kind,
            duration_s=float(duration_s),
            depth_mm=depth,
            orientation_deg=orient,
            roi_offset_mm=offset,
        )
        if kind == "sine":
            plans.append(ExperimentPlan(**common, **_draw_sine(rng, session, depth, v_max, a_max)))
            continue
        for _ in range(100):
            p = ExperimentPlan(**common, **_draw_spline(rng, session))
            v, a = peak_rates(p, rate_hz)
            if v <= v_max and a <= a_max:
                plans.append(p)
                break
        else:
            raise ValueError(
                f"spline of depth {depth:.3g} mm with knots every {session['spline_knot_s']} s: "
                f"peak {v:.3g} mm/s or {a:.3g} mm/s^2 above the hexapod's limits "
                f"{v_max:.3g} mm/s, {a_max:.3g} mm/s^2; raise session.spline_knot_s"
            )
    return plans


def to_max_depth(
    plan: ExperimentPlan, session: Mapping[str, Any], hexapod: Mapping[str, Any]
) -> ExperimentPlan:
    """The plan driven to the deepest point of the range (session.depth_max_mm), fastest sine
    (capped so its peak speed stays under 90 % of hexapod.max_velocity)."""
    depth = float(session["depth_max_mm"])
    if plan.kind == "sine":
        amp = depth / 2
        f_cap = 0.9 * hexapod["max_velocity"] / (2 * math.pi * amp)
        f = min(float(session["sine_freq_max_hz"]), f_cap)
        return dataclasses.replace(
            plan, depth_mm=depth, amplitude_mm=amp, offset_mm=amp, frequency_hz=f
        )
    return dataclasses.replace(plan, depth_mm=depth)

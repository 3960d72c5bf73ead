"""`rig calibrate surface`: the surface's height and tilt, from force onsets at several points.

At each point of a circle pattern (centre plus `surface_points - 1` on a circle of
`surface_radius_mm`, inside the OCT field of view and the workspace) the tip starts
`session.approach_height_mm` above the expected surface, is tared out of contact, and the slow
contact search (rig.procedure.Procedure.find_contact, the session's own) pushes until the tip
force passes `calibrate.surface_probe_n`; then it retracts. The contact threshold alone would
place the surface where the force first passes it, some tens of micrometres deep; instead the
tip then steps through the onset, each step held and averaged (so no timing between the pose and
force streams enters), and the axial tip force against the travel along the needle is fitted
with F = a * max(0, s - s0)^n: the onset s0 is the contact point. A plane through the points (least squares) gives
`[session] surface_z_mm` (at the reference tip position) and `surface_tilt_deg` (about X, then
Y, as the approach and the trajectories use them).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from rig.calibrate.motion import CalibrationError, CalibrationRig, Collector

# the onset is stepped through from BACK_MM before the search's contact to DEEP_MM past it (or
# until the force passes PROBE_N), every STEP_MM held HOLD_S and averaged AVERAGE_S
BACK_MM, DEEP_MM, STEP_MM = 0.3, 0.35, 0.025
HOLD_S, AVERAGE_S = 0.15, 0.25
PROBE_N = 0.12
# after the first point, each search starts this far above the surface the first one found (the
# pattern's lateral reach times any plausible tilt is far less): seconds of air travel saved
RESTART_MM = 0.4


def pattern(points: int, radius_mm: float) -> np.ndarray:
    """(points, 2) lateral offsets: the centre, then the rest evenly on the circle."""
    k = points - 1
    ang = 2 * math.pi * np.arange(k) / k
    return np.vstack([[0.0, 0.0], np.column_stack([np.cos(ang), np.sin(ang)]) * radius_mm])


def onset(travel_mm: np.ndarray, force_n: np.ndarray, noise_n: float) -> tuple[float, dict]:
    """s0 of F = a * max(0, s - s0)^n fitted to the approach (travel along the needle, axial
    tip force); the data from the start of the approach to where the push ends."""
    s, f = np.asarray(travel_mm, float), np.asarray(force_n, float)
    above = f > 3 * noise_n
    if above.sum() < 5 or (~above).sum() < 2:
        raise CalibrationError(
            f"surface: {int(above.sum())} steps in contact and {int((~above).sum())} in air "
            "around the onset (need 5 and 2)"
        )
    s_first = s[np.argmax(above)]  # the force is clearly there from here on
    s_end = float(s.max())

    def model(p, s_):
        s0, log_a, n = p
        return np.exp(log_a) * np.maximum(0.0, s_ - s0) ** n

    def resid(p):
        return (model(p, s) - f) / noise_n

    depth = max(s_end - s_first, 1e-3)
    p0 = [s_first - 0.3 * depth, math.log(max(float(f.max()), 1e-3) / depth**1.4), 1.4]
    lo, hi = np.array([s.min(), -20.0, 1.0]), np.array([s_end, 20.0, 3.0])
    p0 = np.clip(p0, lo + 1e-9, hi - 1e-9)
    sol = least_squares(resid, p0, bounds=(lo, hi), x_scale=[0.01, 1, 0.1])
    s0, log_a, n = sol.x
    rms = float(np.sqrt(np.mean(sol.fun**2)))
    return float(s0), {"a": float(math.exp(log_a)), "n": float(n), "rms_noise": rms}


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """z = c0 + gx x + gy y through (K, 3) points: (coefficients, residuals mm, condition)."""
    a = np.column_stack([np.ones(len(points)), points[:, 0], points[:, 1]])
    coef, *_ = np.linalg.lstsq(a, points[:, 2], rcond=None)
    sv = np.linalg.svd(a - np.r_[0, a[:, 1:].mean(axis=0)], compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    return coef, points[:, 2] - a @ coef, cond


def tilt_of(gx: float, gy: float) -> tuple[float, float]:
    """Tilt (about X, then Y; deg) of the plane z = c + gx x + gy y: n = Rx(a) Ry(b) e_z."""
    n = np.array([-gx, -gy, 1.0])
    n /= np.linalg.norm(n)
    b = math.asin(n[0])
    a = math.atan2(-n[1], n[2])
    return math.degrees(a), math.degrees(b)


@dataclass
class SurfaceFit:
    surface_z_mm: float
    tilt_deg: tuple[float, float]
    points: np.ndarray  # (K, 3) contact points, world mm
    residual_mm: np.ndarray
    onsets: list[dict]

    def session_section(self) -> dict:
        return {
            "surface_z_mm": round(self.surface_z_mm, 5),
            "surface_tilt_deg": [round(x, 4) for x in self.tilt_deg],
        }


def probe(
    rig: CalibrationRig, dx: float, dy: float, index: int, h: float
) -> tuple[np.ndarray, dict]:
    """One point: h above it, tare, the contact search, then steps through the onset (each held
    and averaged: no timing enters), back above it."""
    proc = rig.procedure
    what = f"calibrate surface point {index}"
    orient = (0.0, 0.0, 0.0)
    above = rig.check_pose(proc.pose_above_point(dx, dy, orient, h), what)
    rig.move(above, what)
    rig.settle()
    proc.tare(above)
    direction = proc.geometry.needle_world(orient)
    contact = proc.find_contact(above, orient)
    s_c = float((contact[:3] - above[:3]) @ direction)
    steps = np.arange(s_c - BACK_MM, s_c + DEEP_MM + 1e-9, STEP_MM)
    rig.hexapod.set_velocity(float(rig.cfg["session"]["approach_speed"]) * 5)
    travel, force, noise = [], [], []
    try:
        for s_k in steps:
            pose = above.copy()
            pose[:3] += s_k * direction
            proc.move_and_wait(rig.check_pose(pose, what))
            time.sleep(HOLD_S)
            with Collector().attached(rig.fanout) as col:
                rig.average(AVERAGE_S)
            tips = np.array(col.tips)
            travel.append(s_k)
            force.append(-float(tips[:, 2].mean()))  # tip z is along the needle: a push is < 0
            noise.append(float(tips[:, 2].std(ddof=1)) / math.sqrt(len(tips)))
            if force[-1] > PROBE_N:
                break
    finally:
        rig.move(above, f"{what} (retract)")
    data = (np.array(travel), np.array(force), float(np.median(noise)))
    s0, info = onset(*data)
    info.update(onset_mm=s0, threshold_depth_mm=s_c - s0, steps=len(travel), data=data)
    info.update(tip_above=proc.geometry.tip(above), direction=direction)
    return proc.geometry.tip(above) + s0 * direction, info


def joint_onsets(datas: list[tuple[np.ndarray, np.ndarray, float]], first: list[float]):
    """Every point's onset with one material (a, n) shared by all: the onsets no longer trade
    off against each point's own exponent. `first`: the single-point onsets (the start)."""
    k = len(datas)

    def resid(p):
        a, n = math.exp(p[0]), p[1]
        out = [(a * np.maximum(0.0, s - p[2 + i]) ** n - f) / sd
               for i, (s, f, sd) in enumerate(datas)]  # fmt: skip
        return np.concatenate(out)

    p0 = np.r_[math.log(0.25), 1.4, first]
    lo = np.r_[-20.0, 1.0, [d[0].min() for d in datas]]
    hi = np.r_[20.0, 3.0, [d[0].max() for d in datas]]
    sol = least_squares(resid, np.clip(p0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi),
                        x_scale=np.r_[1.0, 0.1, [0.01] * k])  # fmt: skip
    return sol.x[2:], {"a": math.exp(sol.x[0]), "n": float(sol.x[1]),
                       "rms_noise": float(np.sqrt(np.mean(sol.fun**2)))}  # fmt: skip


def calibrate_surface(rig: CalibrationRig) -> SurfaceFit:
    c = rig.cfg["calibrate"]
    offsets = pattern(int(c["surface_points"]), float(c["surface_radius_mm"]))
    fov = rig.cfg["oct"]["fov_mm"]
    if float(c["surface_radius_mm"]) > min(fov[0], fov[1]) / 2:
        raise CalibrationError(
            f"calibrate.surface_radius_mm = {c['surface_radius_mm']:g}: must be <= half the OCT "
            f"field of view (oct.fov_mm = {list(fov)})"
        )
    h = float(rig.cfg["session"]["approach_height_mm"])
    for i, (dx, dy) in enumerate(offsets):  # every pose refused before anything moves
        rig.check_pose(rig.procedure.pose_above_point(dx, dy, (0, 0, 0), h), f"surface point {i}")
    points, infos = [], []
    ref = rig.procedure.reference_tip.copy()
    for i, (dx, dy) in enumerate(offsets):
        rig.log(f"calibrate surface: point {i} at ({dx:+.2f}, {dy:+.2f}) mm")
        p, info = probe(rig, float(dx), float(dy), i, h if i == 0 else min(h, RESTART_MM))
        if i == 0:  # the later searches start just above the height found here
            rig.procedure.reference_tip[2] = p[2]
        points.append(p)
        infos.append(info)
    rig.procedure.reference_tip = ref
    s0s, shared = joint_onsets([i["data"] for i in infos], [i["onset_mm"] for i in infos])
    for info, s0 in zip(infos, s0s, strict=True):
        info.update(joint_onset_mm=float(s0), shared=shared)
    points = [i["tip_above"] + s0 * i["direction"] for i, s0 in zip(infos, s0s, strict=True)]
    pts = np.array(points)
    coef, resid, _ = fit_plane(pts)
    tp_z = ref[2] - float(rig.cfg["session"]["surface_z_mm"])  # the tip's Z at platform Z = 0
    z_ref = coef[0] + coef[1] * ref[0] + coef[2] * ref[1]
    return SurfaceFit(float(z_ref - tp_z), tilt_of(coef[1], coef[2]), pts, resid, infos)

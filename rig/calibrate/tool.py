"""`rig calibrate tool`: sensor bias, tool mass, centre of mass and sensor mounting rotation.

With the needle in air, the sensor sees its bias plus the tool's weight, rotated into the sensor
frame by the platform's orientation and the sensor's mounting rotation R_m:

    f_i = b_f + m * u_i,   t_i = b_t + (m c) x u_i,   u_i = R_m^T R_p(U_i, V_i, W_i)^T (0, 0, -g)

Given R_m the model is linear in (b, m, m c); R_m itself comes first from the direction of the
measured gravity forces against the expected ones (Kabsch on the bias-free differences), then
all of it is refined together (scipy least_squares over R_m, the linear part solved inside).
Every pose's mean is weighted by its own noise (sample spread / sqrt(n)), so the residuals are
in units of that noise, and the condition number of the (column-normalised) design matrix tells
whether the orientations determine the fit. Slow sensor drift is removed by revisiting the
reference orientation every few poses and subtracting its change, interpolated in time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from recorder.transform import G, pi_rotation
from rig.calibrate.motion import Averaged, CalibrationError, CalibrationRig

GRAVITY = np.array([0.0, 0.0, -G])


def _van_der_corput(k: int) -> float:
    x, d = 0.0, 0.5
    while k:
        x += d * (k & 1)
        k >>= 1
        d /= 2
    return x


def orientations(count: int, range_deg: Sequence[float]) -> np.ndarray:
    """`count` orientations (U V W) spread over +-range: tilt directions evenly around, each on
    the edge of the U/V range (the largest tilts give the most information), W cycling through
    +range, -range and 0 (so every axis is exercised). Visited in van der Corput order (opposite
    directions first, then the halves between): a tilt that turned slowly around the circle over
    the sweep would look like the sensor's slow drift, and the fit could not tell them apart."""
    r = np.asarray(range_deg, float)
    out = []
    for k in range(count):
        a = 2 * math.pi * (k + 0.5) / count
        c, s = math.cos(a), math.sin(a)
        edge = 1.0 / max(abs(c), abs(s))  # out to the square's edge
        w = r[2] * (1.0, -1.0, 0.0)[k % 3]
        out.append([r[0] * c * edge, r[1] * s * edge, w])
    order = np.argsort([_van_der_corput(k) for k in range(count)], kind="stable")
    return np.asarray(out)[order]


def uvw_of(r: np.ndarray) -> np.ndarray:
    """U V W (deg) with R = Rx(U) Ry(V) Rz(W): PI's order, as [tool] sensor_rotation_deg."""
    v = math.asin(max(-1.0, min(1.0, r[0, 2])))
    u = math.atan2(-r[1, 2], r[2, 2])
    w = math.atan2(-r[0, 1], r[0, 0])
    return np.degrees([u, v, w])


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass
class ToolFit:
    mass_kg: float
    com_mm: np.ndarray
    rotation_deg: np.ndarray
    bias: np.ndarray  # (6,) N, N*m
    condition: float
    residual: np.ndarray  # (K, 6) measured - model, N and N*m
    noise: np.ndarray  # (6,) noise of one pose's mean
    rms_ratio: float  # force residual RMS / the noise of a pose mean
    uvw: np.ndarray  # (K, 3) the orientations fitted
    extra: dict = field(default_factory=dict)

    def model(self, uvw: np.ndarray) -> np.ndarray:
        return gravity_model(self.mass_kg, self.com_mm, self.rotation_deg, uvw) + self.bias

    def tool_section(self, tool) -> dict:
        """The `[tool]` values this fit replaces (the geometry keys stay as they are)."""
        return {
            **{k: tool[k] for k in ("needle_axis", "needle_length_mm", "sensor_offset_mm")},
            "mass_kg": round(float(self.mass_kg), 7),
            "com_mm": [round(float(x), 4) for x in self.com_mm],
            "sensor_rotation_deg": [round(float(x), 4) for x in self.rotation_deg],
        }


def gravity_model(mass_kg, com_mm, rotation_deg, uvw) -> np.ndarray:
    """(K, 6) gravity wrench on the sensor (no bias), as recorder.transform models it."""
    r_m = pi_rotation(rotation_deg)
    u = np.einsum("ij,kjl,l->ki", r_m.T, np.transpose(pi_rotation(uvw), (0, 2, 1)), GRAVITY)
    f = mass_kg * u
    t = np.cross(np.asarray(com_mm, float) * 1e-3, f)
    return np.hstack([f, t])


def _design(u: np.ndarray, hats: np.ndarray) -> np.ndarray:
    """(6K, 6J + 4) design matrix of (bias at J knots, m g, m g c) for unit gravity directions
    u (K, 3); hats (K, J) weighs each knot's bias at each point (piecewise-linear drift)."""
    k, j = hats.shape
    a = np.zeros((6 * k, 6 * j + 4))
    for i in range(k):
        rows = slice(6 * i, 6 * i + 6)
        a[rows, : 6 * j] = np.kron(hats[i], np.eye(6))
        a[6 * i : 6 * i + 3, 6 * j] = u[i]
        a[6 * i + 3 : 6 * i + 6, 6 * j + 1 :] = -_skew(u[i])  # (m c) x u = -u x (m c)
    return a


def hat_matrix(t_ns: np.ndarray, knots_ns: np.ndarray) -> np.ndarray:
    """(K, J) piecewise-linear interpolation weights of times between knots (clamped)."""
    t, kn = np.asarray(t_ns, float), np.asarray(knots_ns, float)
    if len(kn) < 2:
        return np.ones((len(t), 1))
    eye = np.eye(len(kn))
    return np.column_stack([np.interp(t, kn, eye[j]) for j in range(len(kn))])


def _solve_linear(rot: Rotation, a_p, w, sigma, hats):
    u = rot.inv().apply(a_p)  # gravity in the sensor frame, R_m^T a
    a = _design(u, hats)
    s = np.tile(1.0 / sigma, len(u))
    aw, yw = a * s[:, None], w.reshape(-1) * s
    x, *_ = np.linalg.lstsq(aw, yw, rcond=None)
    return x, aw, yw


def fit_tool(uvw, wrenches, noise, r0_deg=(0, 0, 0), hats=None) -> ToolFit:
    """Least-squares fit of bias, mass, centre of mass and mounting rotation (module docstring).

    uvw (K, 3) deg, wrenches (K, 6) pose means, noise (6,) the noise of one mean; hats (K, J):
    the bias as J knots of a piecewise-linear drift (default: one constant bias)."""
    uvw = np.asarray(uvw, float).reshape(-1, 3)
    w = np.asarray(wrenches, float).reshape(-1, 6)
    sigma = np.maximum(np.asarray(noise, float), 1e-12)
    hats = np.ones((len(w), 1)) if hats is None else np.asarray(hats, float)
    if len(uvw) < 4:
        raise CalibrationError(f"tool fit: {len(uvw)} orientations; at least 4 are needed")
    a_p = np.einsum("kji,j->ki", pi_rotation(uvw), GRAVITY) / G  # gravity, platform frame
    # first guess of R_m: Kabsch on the bias-free (centred) forces against the expected ones
    x_c = a_p - a_p.mean(axis=0)
    y_c = w[:, :3] - w[:, :3].mean(axis=0)
    uu, _, vt = np.linalg.svd(x_c.T @ y_c)  # sum x y^T, with y ~ R^T x
    d = np.sign(np.linalg.det(uu @ vt)) or 1.0
    rot0 = Rotation.from_matrix(uu @ np.diag([1.0, 1.0, d]) @ vt)  # R = (V D U^T)^T
    if np.linalg.matrix_rank(x_c, 1e-6) < 2:
        rot0 = Rotation.from_matrix(pi_rotation(r0_deg))

    def residual(rv):
        x, aw, yw = _solve_linear(Rotation.from_rotvec(rv) * rot0, a_p, w, sigma, hats)
        return aw @ x - yw

    sol = least_squares(residual, np.zeros(3), method="lm", xtol=1e-12, ftol=1e-12)
    rot = Rotation.from_rotvec(sol.x) * rot0
    x, aw, yw = _solve_linear(rot, a_p, w, sigma, hats)
    # the condition of the whole problem: the linear part plus the rotation's columns
    jac = np.hstack([aw, sol.jac])
    norms = np.linalg.norm(jac, axis=0)
    if np.any(norms == 0):
        cond = math.inf
    else:
        sv = np.linalg.svd(jac / norms, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    j = hats.shape[1]
    mg = x[6 * j]
    mass = float(mg / G)
    com_mm = (x[6 * j + 1 :] / mg) * 1e3 if mg != 0 else np.full(3, np.nan)
    rot_deg = uvw_of(rot.as_matrix())
    knots = x[: 6 * j].reshape(j, 6)
    bias_t = hats @ knots  # (K, 6) the bias (with its drift) at every point
    resid = w - (gravity_model(mass, com_mm, rot_deg, uvw) + bias_t)
    rms = float(np.sqrt(np.mean((resid[:, :3] / sigma[:3]) ** 2)))
    fit = ToolFit(mass, com_mm, rot_deg, knots[0], cond, resid, sigma, rms, uvw)
    fit.extra["bias_t"] = bias_t
    return fit


def check_fit(fit: ToolFit, max_condition: float, ratio: float, contact_n: float) -> None:
    """Refuse a fit the orientations cannot determine, a pose in contact, a poor model."""
    if not fit.condition <= max_condition:
        raise CalibrationError(
            f"tool fit: condition number {fit.condition:.3g} > calibrate.max_condition = "
            f"{max_condition:g}: the {len(fit.uvw)} orientations are too few or too similar "
            "(raise calibrate.tool_poses or calibrate.tool_range_deg)"
        )
    f_res = np.linalg.norm(fit.residual[:, :3], axis=1)
    worst = int(np.argmax(f_res))
    if f_res[worst] > contact_n:
        raise CalibrationError(
            f"tool fit: pose {worst} (UVW {np.round(fit.uvw[worst], 2).tolist()} deg) is "
            f"{1000 * f_res[worst]:.1f} mN off the gravity model (> session.contact_threshold_n "
            f"= {contact_n:g} N): the needle touches something; raise calibrate.tool_height_mm"
        )
    if not fit.rms_ratio <= ratio:
        raise CalibrationError(
            f"tool fit: force residual RMS is {fit.rms_ratio:.1f} x the noise of a pose mean "
            f"({1000 * fit.noise[0]:.3f} mN) > calibrate.residual_ratio = {ratio:g}: the sensor "
            "drifts, the tool moves, or something touches it"
        )
    if not (fit.mass_kg > 0 and np.all(np.isfinite(fit.com_mm))):
        raise CalibrationError(f"tool fit: mass {fit.mass_kg:.4g} kg is not positive")


# ---------------------------------------------------------------------------------- on the rig
@dataclass
class ToolSweep:
    uvw: np.ndarray  # (K, 3) measured orientations, every visit (the references included)
    raw: np.ndarray  # (K, 6) each visit's mean raw wrench
    t_ns: np.ndarray  # (K,) each window's middle
    is_ref: np.ndarray  # (K,) bool: a visit of the reference orientation
    noise: np.ndarray  # (6,) noise of one visit's mean
    sample_std: np.ndarray  # (6,) per-sample noise

    def hats(self) -> np.ndarray:
        """The drift's knots: the reference visits (one constant bias without them)."""
        return hat_matrix(self.t_ns, self.t_ns[self.is_ref] if self.is_ref.sum() >= 2 else [])


def plan_sweep(rig: CalibrationRig) -> list[tuple[str, np.ndarray]]:
    """(what, pose) in visiting order: the reference orientation between every few poses."""
    c, proc = rig.cfg["calibrate"], rig.procedure
    uvw = orientations(int(c["tool_poses"]), c["tool_range_deg"])
    h = float(c["tool_height_mm"])
    every = int(c["tool_reference_every"])
    ref = proc.pose_above_point(0.0, 0.0, (0.0, 0.0, 0.0), h)
    seq: list[tuple[str, np.ndarray]] = [("reference", ref)]
    for i, o in enumerate(uvw):
        seq.append((f"pose {i}", proc.pose_above_point(0.0, 0.0, o, h)))
        if every and ((i + 1) % every == 0 or i == len(uvw) - 1):
            seq.append(("reference", ref))
    if not every:
        seq.append(("reference", ref))
    for what, pose in seq:
        rig.check_pose(pose, f"calibrate tool {what}")
    return seq


def sweep(rig: CalibrationRig, seq: list[tuple[str, np.ndarray]]) -> ToolSweep:
    """Visit every pose, settle, average (the drift is fitted from the reference visits)."""
    avg_s = float(rig.cfg["calibrate"]["average_s"])
    got: list[Averaged] = []
    for k, (what, pose) in enumerate(seq, 1):
        rig.move(pose, f"calibrate tool {what}")
        rig.settle()
        got.append(rig.average(avg_s))
        rig.procedure.check_latch("calibrate tool")
        # the sweep takes a minute or two: say where it is (a silent command looks hung)
        rig.log(f"calibrate tool: pose {k}/{len(seq)} ({what}, U V W "
                f"{np.round(pose[3:6], 2).tolist()} deg) averaged over {avg_s:g} s")  # fmt: skip
    sample_std = np.median(np.array([g.std for g in got]), axis=0)
    n = float(np.median([g.n for g in got]))
    return ToolSweep(
        np.array([g.pose[3:6] for g in got]), np.array([g.mean for g in got]),
        np.array([g.t_ns for g in got], np.int64), np.array([w == "reference" for w, _ in seq]),
        sample_std / math.sqrt(n), sample_std,
    )  # fmt: skip


def tip_force_per_pose(tool, fit: ToolFit, sw: ToolSweep) -> np.ndarray:
    """(K,) |tip force| a session would see at each visit with this [tool], tared at the first
    reference visit (as a session tares at its start pose), the fitted drift taken out: out of
    contact, all of it is error."""
    from recorder.transform import ForceChain

    w = sw.raw - (fit.extra["bias_t"] - fit.extra["bias_t"][0])
    chain = ForceChain.from_tool(tool)
    chain.set_tare(w[:1], tuple(sw.uvw[0]))
    _, tip = chain.process(w, sw.uvw)
    return np.linalg.norm(tip[:, :3], axis=1)

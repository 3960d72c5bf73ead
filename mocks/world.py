"""One simulated physical world shared by every mock server: needle, phantom or tissue, forces.

The hexapod mock owns the motion (`pose_at(t_ns)`); the world turns poses into the needle tip's
position, the indentation of a (tilted) surface, and a contact force from a nonlinear
viscoelastic model, and serves it to the Net F/T mock (the wrench at the sensor) and to the OCT
mock (the surface dip and where the tip is in the field of view). It integrates on a fixed time
grid (`rate_hz`, >= 1 kHz) in its own thread and records each step in the truth file; queries
between steps interpolate, queries past the newest step integrate up to it first (never past
the present: see Causality), so every consumer sees one consistent history whatever thread asks.

Geometry (docs/design.md, Frames): pose [X Y Z mm, U V W deg], platform rotation R = Rx(U)·Ry(V)·Rz(W)
(PI's order, pivot at the platform origin); the sensor sits at `tool.sensor_offset_mm` with the
TRUE mounting rotation `mock.sensor_rotation_deg`, and the tool's true mass and centre of mass
are `mock.tool_mass_kg`, `mock.tool_com_mm` (the hidden truth: the stack believes `[tool]`,
see `true_tool`); the tip is `needle_length_mm` along `needle_axis`
(platform coordinates) from the sensor origin. The tip frame is recorder.transform's: origin at
the tip, z along the needle (sensor to tip), x the platform's x made orthogonal to z (its y when
the needle lies along x), y = z × x. The surface is the plane through the tip's position at pose (0, 0, surface_z_mm, 0, 0, 0),
its normal tilted by `surface_tilt_deg` (about X, then Y). World Z is up; gravity is -Z.

Contact model, per material: quasi-linear viscoelasticity (Fung) on a nonlinear spring
h(d) = d^n + c_layer * max(0, d - d_layer)^2 (d in mm; the layer term is the tissue's stiffer
deeper structure), normal force F = k * (g_inf*h + sum q_i) + p, where each Maxwell branch
obeys q_i' = g_i * h' - q_i / tau_i and the damping p follows k * lam * h * d' (Hunt-Crossley)
through a first-order lag, p' = (k * lam * h * d' - p) / rate_tau_s. So force depends on
indentation and its rate, relaxes at a held depth, and depends on history (of the spot: a tip
that leaves the surface and comes down more than FRESH_SPOT_MM away meets relaxed material). F >= 0 (no adhesion).
The lag is the damper acting through the material's own compliance (a Maxwell element with a fast
relaxation, ~10-20 ms, as in tissue), so the true force is smooth wherever the motion is, instead
of jumping with every change of the needle's speed. Lateral friction is regularised Coulomb, mu * F opposite the tip's tangential velocity.

Causality: the world integrates on its grid only up to the present (the host clock, when it runs
in its thread), because a pose at a future time can still change (a later MOV retargets it). A
query past the newest committed step is clamped to the present and extrapolated linearly from
the last two committed steps (at most one step ahead): no trial step of a few microseconds,
whose rate terms would magnify any inconsistency, and nothing ever committed from a guessed pose.

Public API:
    World(config, pose_at, truth=None, seed=0, rate_hz=None, t0_ns=None)
    .start(), .close(), .advance_to(t_ns)
    .wrench_provider(t_ns) -> (6,) N, N*m, sensor frame: contact + tool gravity + slow drift
        (mock.netft_drift_n; the Net F/T mock adds bias, noise, saturation and counts)
    .surface_provider(t_ns) -> mocks.oct.Surface  (fields filled by name from .surface_at)
    .surface_at(t_ns) -> dict   indentation_mm, tip_x_mm, tip_y_mm, roi_offset_mm, material,
        tilt_deg, force_n, t_ns
    .drift_at(t_ns) -> (6,)  the slow sensor drift included in wrench_provider
    .tip_force_at(t_ns) -> (3,) N, tip frame;  .indentation_at(t_ns) -> mm
    .set_roi_offset((dx, dy) mm), .set_material(name), .relax()  (per-experiment variation)
    tool_gravity_wrench(pose), tip_position(pose), rotation(u, v, w)  (geometry, pure)
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

G = 9.80665  # m/s^2
# out of contact, a tip this far (mm, laterally) from where it last touched meets fresh material:
# the stress history (Maxwell branches) of the old spot is not the new one's
FRESH_SPOT_MM = 0.5
# how often the world's thread integrates up to the present (each step is still on the grid)
RUN_PERIOD_S = 0.01


@dataclass(frozen=True)
class Material:
    """Contact parameters; forces in N with indentation in mm (k is N per unit of h)."""

    name: str
    k: float  # instantaneous stiffness, N / mm^n
    n: float  # spring exponent (Hertz-like > 1)
    g_inf: float  # relaxed fraction of the instantaneous stiffness
    g: tuple[float, ...]  # Maxwell branch fractions (g_inf + sum(g) = 1)
    tau_s: tuple[float, ...]  # their relaxation times
    lam_s_per_mm: float  # Hunt-Crossley damping, s/mm
    mu: float  # friction coefficient
    layer_depth_mm: float = math.inf  # stiffer structure below this indentation
    layer_gain: float = 0.0  # per mm^2
    rate_tau_s: float = 0.020  # build-up time of the damping term (its Maxwell relaxation)


MATERIALS: dict[str, Material] = {
    # Silicone + TiO2: nearly elastic, mildly rate dependent; ~0.3 N at 1 mm, ~1.3 N at 3 mm.
    "phantom": Material(
        "phantom", k=0.30, n=1.4, g_inf=0.75, g=(0.15, 0.10), tau_s=(0.2, 3.0),
        lam_s_per_mm=0.15, mu=0.30,
    ),
    # Heart muscle: softer at first, stiffening with depth, more viscous, relaxes more.
    "tissue": Material(
        "tissue", k=0.16, n=1.8, g_inf=0.55, g=(0.30, 0.15), tau_s=(0.3, 4.0),
        lam_s_per_mm=0.40, mu=0.20, layer_depth_mm=2.0, layer_gain=0.5,
    ),
}  # fmt: skip


def rotation(u: float, v: float, w: float) -> np.ndarray:
    """R = Rx(u)·Ry(v)·Rz(w), degrees (PI's U->V->W order with moving axes)."""
    return np.array(_rotation_rows(u, v, w))


def _rotation_rows(u: float, v: float, w: float) -> tuple:
    """rotation(u, v, w) as nested tuples of rows, for the world's float arithmetic."""
    a, b, c = math.radians(u), math.radians(v), math.radians(w)
    ca, sa, cb, sb, cc, sc = (
        math.cos(a),
        math.sin(a),
        math.cos(b),
        math.sin(b),
        math.cos(c),
        math.sin(c),
    )
    return (
        (cb * cc, -cb * sc, sb),
        (ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb),
        (sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb),
    )


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _mv(m, v) -> tuple:
    """m @ v (3x3 rows, 3-vector)."""
    return (_dot(m[0], v), _dot(m[1], v), _dot(m[2], v))


def _mtv(m, v) -> tuple:
    """m.T @ v."""
    return (
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    )


def _cross3(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@dataclass(frozen=True)
class Tool:
    sensor_offset_mm: np.ndarray  # platform coordinates
    r_ps: np.ndarray  # sensor axes in platform coordinates
    tip_sensor_mm: np.ndarray  # tip position in sensor coordinates (the lever arm d)
    tip_platform_mm: np.ndarray
    mass_kg: float
    com_sensor_mm: np.ndarray
    r_pt: np.ndarray  # tip axes in platform coordinates

    @classmethod
    def from_section(cls, tool: Mapping[str, Any]) -> Tool:
        axis = np.asarray(tool["needle_axis"], float)
        axis = axis / np.linalg.norm(axis)
        off = np.asarray(tool["sensor_offset_mm"], float)
        r_ps = rotation(*tool["sensor_rotation_deg"])
        tip_p = off + float(tool["needle_length_mm"]) * axis
        # tip frame (as recorder.transform): z along the needle, x the platform's x (its y when
        # the needle lies along x) made orthogonal to z, y = z x x
        ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = ref - (ref @ axis) * axis
        x /= np.linalg.norm(x)
        r_pt = np.column_stack([x, np.cross(axis, x), axis])
        return cls(
            r_pt=r_pt,
            sensor_offset_mm=off,
            r_ps=r_ps,
            tip_sensor_mm=r_ps.T @ (tip_p - off),
            tip_platform_mm=tip_p,
            mass_kg=float(tool["mass_kg"]),
            com_sensor_mm=np.asarray(tool["com_mm"], float),
        )

    def sensor_rotation(self, pose: np.ndarray) -> np.ndarray:
        """Sensor axes in world coordinates."""
        return rotation(pose[3], pose[4], pose[5]) @ self.r_ps

    def tip_position(self, pose: np.ndarray) -> np.ndarray:
        return (
            np.asarray(pose[:3], float) + rotation(pose[3], pose[4], pose[5]) @ self.tip_platform_mm
        )

    def wrench(
        self, pose: np.ndarray, tip_force_world: np.ndarray, r_ws: np.ndarray | None = None
    ) -> np.ndarray:
        """Wrench on the sensor, sensor frame: tip force plus tool gravity, torques about its origin."""
        if r_ws is None:
            r_ws = self.sensor_rotation(pose)
        f_tip = r_ws.T @ tip_force_world
        f_grav = r_ws[2] * (-self.mass_kg * G)  # r_ws.T @ (0, 0, -m g)
        out = np.empty(6)
        out[:3] = f_tip + f_grav
        out[3:] = np.add(
            _cross3(self.tip_sensor_mm * 1e-3, f_tip), _cross3(self.com_sensor_mm * 1e-3, f_grav)
        )
        return out


def _section(config: Any, name: str) -> Mapping[str, Any]:
    return config[name]


def true_tool(tool: Mapping[str, Any], mock: Mapping[str, Any]) -> dict[str, Any]:
    """The real tool: the needle's geometry from `[tool]` (shared), its mass, centre of mass and
    sensor mounting rotation from the `[mock]` truth (which the stack never reads)."""
    out = dict(tool)
    out["mass_kg"] = float(mock["tool_mass_kg"])
    out["com_mm"] = [float(x) for x in mock["tool_com_mm"]]
    out["sensor_rotation_deg"] = [float(x) for x in mock["sensor_rotation_deg"]]
    return out


class World:
    """The needle, the surface and the contact force; thread-safe providers for the mocks."""

    def __init__(
        self,
        config: Any,
        pose_at: Callable[[int], np.ndarray],
        truth: Any = None,
        seed: int = 0,
        *,
        rate_hz: float | None = None,
        t0_ns: int | None = None,
        history_s: float = 4.0,
    ):
        mock = _section(config, "mock")
        self.tool = Tool.from_section(true_tool(_section(config, "tool"), mock))
        self.pose_at = pose_at
        self.truth = truth
        self.rng = np.random.default_rng(seed)
        self.rate_hz = float(rate_hz or mock["world_rate_hz"])
        if self.rate_hz < 1000.0:
            raise ValueError(f"World rate_hz = {self.rate_hz}: must be >= 1000 (truth at >= 1 kHz)")
        self.dt_ns = int(round(1e9 / self.rate_hz))
        self.set_material(mock["material"])
        self.surface_z_mm = float(mock["surface_z_mm"])
        tilt = [float(x) for x in mock["surface_tilt_deg"]]
        self.tilt_deg = tuple(tilt)
        self.normal = rotation(tilt[0], tilt[1], 0.0) @ np.array([0.0, 0.0, 1.0])
        self.surface_point = self.tool.tip_position(np.array([0, 0, self.surface_z_mm, 0, 0, 0.0]))
        self.roi_offset_mm = np.zeros(2)
        self.drift_n = float(mock["netft_drift_n"])
        amp = self.drift_n * np.array([1, 1, 1, 0.02, 0.02, 0.02])  # N, and N*m over a 20 mm arm
        self._drift_amp = amp * self.rng.uniform(0.5, 1.0, 6)
        self._drift_w = 2 * np.pi / self.rng.uniform(120.0, 600.0, 6)
        self._drift_phase = self.rng.uniform(0, 2 * np.pi, 6)
        self._drift_0 = np.sin(self._drift_phase)
        # in-plane axes of the surface: the OCT field of view's x and y
        ex = rotation(tilt[0], tilt[1], 0.0) @ np.array([1.0, 0.0, 0.0])
        self.plane_x = ex
        self.plane_y = np.cross(self.normal, ex)
        vec = lambda a: tuple(float(x) for x in np.asarray(a, float).reshape(-1))  # noqa: E731
        rows = lambda r: tuple(vec(x) for x in np.asarray(r, float))  # noqa: E731
        self._geometry = {  # fixed for the world's life, as floats for _step
            "tip_platform": vec(self.tool.tip_platform_mm),
            "r_ps": rows(self.tool.r_ps),
            "r_pt": rows(self.tool.r_pt),
            "tip_sensor_m": vec(self.tool.tip_sensor_mm * 1e-3),
            "com_sensor_m": vec(self.tool.com_sensor_mm * 1e-3),
            "normal": vec(self.normal),
            "surface_point": vec(self.surface_point),
            "plane_x": vec(self.plane_x),
            "plane_y": vec(self.plane_y),
        }
        self._lock = threading.RLock()
        self._t0 = t0_ns
        # state at the newest committed grid step
        self._t = None  # int ns
        self._tip = None  # world mm
        self._h = 0.0
        self._d = 0.0
        self._q = np.zeros(len(self.material.g))
        self._p = 0.0  # the damping force, N (lags k * lam * h * d' by rate_tau_s)
        self._spot: np.ndarray | None = None  # tip x, y (world mm) where it last touched
        # history: columns t, indentation, tip force (tip frame, 3), wrench (6), tip xy (2)
        cap = int(history_s * self.rate_hz)
        self._cap = max(cap, 64)
        self._hist_t = np.zeros(2 * self._cap, np.int64)
        self._hist = np.zeros((2 * self._cap, 12))
        self._n = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.steps = 0

    # ------------------------------------------------------------------ variation hooks
    def set_material(self, name: str, **changes: float) -> None:
        """Switch the material (the session's per-experiment variation; changes scale fields)."""
        if name not in MATERIALS:
            raise ValueError(f"mock.material = {name!r}: must be one of {sorted(MATERIALS)}")
        m = replace(MATERIALS[name], **changes) if changes else MATERIALS[name]
        if abs(m.g_inf + sum(m.g) - 1.0) > 1e-6:
            raise ValueError(f"material {name}: g_inf + sum(g) = {m.g_inf + sum(m.g)}, must be 1")
        with getattr(self, "_lock", threading.RLock()):
            self.material = m
            self._q = np.zeros(len(m.g))
            self._p = 0.0

    def set_roi_offset(self, offset_mm) -> None:
        """Move the OCT region of interest (mm, in the surface plane): a new speckle pattern."""
        off = np.asarray(offset_mm, float).reshape(2)
        with self._lock:
            self.roi_offset_mm = off

    def relax(self) -> None:
        """Forget the material's stress history (a fresh spot between experiments)."""
        with self._lock:
            self._q[:] = 0.0
            self._p = 0.0

    # ------------------------------------------------------------------ the physics
    def _spring(self, d: float) -> float:
        m = self.material
        h = d**m.n if d > 0 else 0.0
        if d > m.layer_depth_mm:
            h += m.layer_gain * (d - m.layer_depth_mm) ** 2
        return h

    def _step(self, t: int, state: tuple) -> tuple:
        """One step from `state` (t, tip, h, d, q, p) to time t; pure apart from reading pose_at.

        In Python floats, not numpy: numpy's per-call overhead on 3-vectors made a step ~150 us,
        and the world takes 1000 a second beside the mocks' servers in one interpreter."""
        t_prev, tip_prev, h_prev, d_prev, q_prev, p_prev = state
        g = self._geometry
        x, y, z, u, v_, w = np.asarray(self.pose_at(t), float).tolist()
        r_p = _rotation_rows(u, v_, w)
        ox, oy, oz = _mv(r_p, g["tip_platform"])
        tip = (x + ox, y + oy, z + oz)
        n = g["normal"]
        sp = g["surface_point"]
        rel = (tip[0] - sp[0], tip[1] - sp[1], tip[2] - sp[2])
        d = max(0.0, -_dot(rel, n))
        h = self._spring(d)
        m = self.material
        q = q_prev.tolist()
        spot = self._spot
        if d == 0.0 and spot is not None:
            if math.hypot(tip[0] - float(spot[0]), tip[1] - float(spot[1])) > FRESH_SPOT_MM:
                q = [0.0] * len(q)  # out of contact and moved on: the next touch is fresh
                p_prev = 0.0
        p = 0.0
        vel = (0.0, 0.0, 0.0)  # the first step: the material starts relaxed at its depth
        if t_prev is not None and t > t_prev:
            dt = (t - t_prev) * 1e-9
            dh = h - h_prev
            for i, (gi, tau) in enumerate(zip(m.g, m.tau_s, strict=True)):
                e = math.exp(-dt / tau)
                q[i] = q[i] * e + gi * dh * (tau / dt) * (1.0 - e)
            d_rate = (d - d_prev) / dt
            vel = tuple((a - b) / dt for a, b in zip(tip, tip_prev.tolist(), strict=True))
            if d > 0:
                drive = m.k * m.lam_s_per_mm * h * d_rate
                e = math.exp(-dt / m.rate_tau_s) if m.rate_tau_s > 0 else 0.0
                p = p_prev * e + drive * (1.0 - e)
        fn = 0.0
        if d > 0:
            fn = max(0.0, m.k * (m.g_inf * h + sum(q)) + p)
        force = (fn * n[0], fn * n[1], fn * n[2])
        if fn > 0:
            vn = _dot(vel, n)
            vt = (vel[0] - vn * n[0], vel[1] - vn * n[1], vel[2] - vn * n[2])
            c = m.mu * fn / math.sqrt(_dot(vt, vt) + 0.05**2)
            force = (force[0] - c * vt[0], force[1] - c * vt[1], force[2] - c * vt[2])
        # sensor frame: r_ws = r_p @ r_ps, so r_ws.T @ f = r_ps.T @ (r_p.T @ f)
        f_tip = _mtv(g["r_ps"], _mtv(r_p, force))
        mg = -self.tool.mass_kg * G
        f_grav = _mtv(g["r_ps"], (r_p[2][0] * mg, r_p[2][1] * mg, r_p[2][2] * mg))
        t1 = _cross3(g["tip_sensor_m"], f_tip)
        t2 = _cross3(g["com_sensor_m"], f_grav)
        f_tipframe = _mtv(g["r_pt"], _mtv(r_p, force))
        roi = self.roi_offset_mm
        row = np.array(
            [d, *f_tipframe,
             f_tip[0] + f_grav[0], f_tip[1] + f_grav[1], f_tip[2] + f_grav[2],
             t1[0] + t2[0], t1[1] + t2[1], t1[2] + t2[2],
             _dot(rel, g["plane_x"]) - float(roi[0]), _dot(rel, g["plane_y"]) - float(roi[1])]
        )  # fmt: skip
        return (t, np.array(tip), h, d, np.array(q), p), row

    def _commit(self, t: int, row: np.ndarray) -> None:
        if self._n == len(self._hist_t):
            keep = self._cap
            self._hist_t[:keep] = self._hist_t[self._n - keep : self._n]
            self._hist[:keep] = self._hist[self._n - keep : self._n]
            self._n = keep
        self._hist_t[self._n] = t
        self._hist[self._n] = row
        self._n += 1
        self.steps += 1
        if self.truth is not None:
            self.truth.tip(t, row[1:4], row[0])

    def advance_to(self, t_ns: int) -> None:
        """Integrate every grid step up to t_ns (idempotent; any thread)."""
        with self._lock:
            if self._t0 is None:
                self._t0 = int(t_ns)
            if self._t is None:
                if t_ns < self._t0:
                    return
                state, row = self._step(self._t0, (None, None, 0.0, 0.0, self._q, 0.0))
                self._set_state(state)
                self._commit(self._t0, row)
            while self._t + self.dt_ns <= t_ns:
                state, row = self._step(self._t + self.dt_ns, self._state())
                self._set_state(state)
                self._commit(state[0], row)
                if state[3] > 0.0:
                    self._spot = state[1][:2].copy()
                elif not state[4].any():
                    self._spot = None

    def _state(self) -> tuple:
        return (self._t, self._tip, self._h, self._d, self._q, self._p)

    def _set_state(self, s: tuple) -> None:
        self._t, self._tip, self._h, self._d, self._q, self._p = s

    def _row_at(self, t_ns: int) -> np.ndarray:
        t_ns = int(t_ns)
        with self._lock:
            if self._thread is not None:  # running on the host clock: the future is not known
                now = time.monotonic_ns()
                t_ns = min(t_ns, now)
                self.advance_to(now)  # all of the past, so t_ns is interpolated where it can be
            else:
                self.advance_to(t_ns)
            if self._t is None:  # before the world began: the first state
                self.advance_to(self._t0)
                return self._hist[0].copy()
            if t_ns > self._t:  # less than one step past the newest: extrapolate, commit nothing
                n = self._n
                if n < 2:
                    return self._hist[n - 1].copy()
                a, b = self._hist[n - 2], self._hist[n - 1]
                if b[0] == 0.0 or a[0] == 0.0:  # out of (or just making) contact: hold
                    return b.copy()
                f = (t_ns - self._hist_t[n - 1]) / (self._hist_t[n - 1] - self._hist_t[n - 2])
                row = b + min(f, 1.0) * (b - a)
                row[0] = max(row[0], 0.0)
                return row
            ts = self._hist_t[: self._n]
            i = int(np.searchsorted(ts, t_ns))
            if i == 0:
                return self._hist[0].copy()
            if ts[i] == t_ns:
                return self._hist[i].copy()
            f = (t_ns - ts[i - 1]) / (ts[i] - ts[i - 1])
            return self._hist[i - 1] + f * (self._hist[i] - self._hist[i - 1])

    # ------------------------------------------------------------------ providers
    def wrench_provider(self, t_ns: int) -> np.ndarray:
        """Contact + tool gravity + the sensor's slow drift (the Net F/T mock has none)."""
        return self._row_at(t_ns)[4:10] + self.drift_at(t_ns)

    def drift_at(self, t_ns: int) -> np.ndarray:
        """Slow sensor drift: one sinusoid per axis (periods 2-10 min), zero at the world's start."""
        if self._t0 is None or self.drift_n == 0:
            return np.zeros(6)
        s = (int(t_ns) - self._t0) * 1e-9
        return self._drift_amp * (np.sin(self._drift_w * s + self._drift_phase) - self._drift_0)

    def tip_force_at(self, t_ns: int) -> np.ndarray:
        return self._row_at(t_ns)[1:4]

    def indentation_at(self, t_ns: int) -> float:
        return float(self._row_at(t_ns)[0])

    def surface_at(self, t_ns: int) -> dict:
        row = self._row_at(t_ns)
        with self._lock:
            roi = self.roi_offset_mm.copy()
            material = self.material.name
        return {
            "t_ns": int(t_ns),
            "indentation_mm": float(row[0]),
            "tip_x_mm": float(row[10]),
            "tip_y_mm": float(row[11]),
            "roi_offset_mm": (float(roi[0]), float(roi[1])),
            "material": material,
            # slope of the resting surface along the FOV's x and y (world z up)
            "tilt_deg": (-self.tilt_deg[1], self.tilt_deg[0]),
            "force_n": float(np.linalg.norm(row[1:4])),
        }

    def surface_provider(self, t_ns: int):
        """mocks.oct.Surface built by field name from surface_at (the OCT mock's own type)."""
        from mocks.oct import Surface

        fields = self.surface_at(t_ns)
        names = getattr(Surface, "_fields", None) or getattr(Surface, "__dataclass_fields__", {})
        return Surface(**{k: v for k, v in fields.items() if k in names})

    # ------------------------------------------------------------------ thread
    def start(self) -> World:
        if self._thread is not None:
            return self
        self.advance_to(time.monotonic_ns())
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="world", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        # every query integrates up to the present itself (the Net F/T mock's at its rate): this
        # thread only keeps the truth current when nothing asks, so it need not wake per step
        while not self._stop.is_set():
            self.advance_to(time.monotonic_ns())
            time.sleep(RUN_PERIOD_S)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> World:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def tool_gravity_wrench(tool_section: Mapping[str, Any], pose) -> np.ndarray:
    """The wrench tool gravity alone puts on the sensor (sensor frame) at a pose."""
    return Tool.from_section(tool_section).wrench(np.asarray(pose, float), np.zeros(3))


def tip_position(tool_section: Mapping[str, Any], pose) -> np.ndarray:
    return Tool.from_section(tool_section).tip_position(np.asarray(pose, float))

"""Force processing: counts -> SI -> minus bias -> minus tool gravity -> needle-tip frame.

Everything is vectorised over (..., 6) wrench arrays [Fx Fy Fz Tx Ty Tz] (N, N·m) and works for
one sample too. Frames (docs/design.md): world (hexapod base, z up) -> platform (pose X Y Z mm, U V W
deg, R = Rx(U)·Ry(V)·Rz(W), rotations about the moving axes) -> sensor (fixed mounting rotation
and offset from [tool]) -> needle tip.

The tip frame: origin at the needle tip; z along the needle axis, pointing from the sensor to the
tip; x is the platform's x axis made orthogonal to z (the platform's y when the needle lies along
x); y = z × x. The tip force is the force the sensor measures, expressed in those axes (so with the
default needle along -z of the platform, a tissue pushing back up on the needle gives Fz' < 0);
the tip torque is about the tip, and is zero for a pure point force at the tip.

ATI's tool transform (ATIDAQ ftconfig.c TTM): F' = R·F, T' = R·(T − d × F), d the new origin in
sensor coordinates, R the rotation from sensor to tool axes.

Gravity: a tool of mass m with centre of mass c (sensor frame) pulls on the sensor with
F_g = m·R_wsᵀ·(0, 0, −g) and T_g = c × F_g, R_ws the sensor axes in world coordinates; that
wrench is subtracted. A tare taken out of contact is the mean minus the gravity at that pose,
so it holds the sensor offset only and stays right when the orientation changes afterwards.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

G = 9.80665
GRAVITY_WORLD = np.array([0.0, 0.0, -G])


# --- rotations ----------------------------------------------------------------------------


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pi_rotation(uvw_deg) -> np.ndarray:
    """PI's U->V->W: R = Rx(U)·Ry(V)·Rz(W) (degrees); (..., 3) angles give (..., 3, 3)."""
    a = np.radians(np.asarray(uvw_deg, float))
    cu, su = np.cos(a[..., 0]), np.sin(a[..., 0])
    cv, sv = np.cos(a[..., 1]), np.sin(a[..., 1])
    cw, sw = np.cos(a[..., 2]), np.sin(a[..., 2])
    r = np.empty(a.shape[:-1] + (3, 3))
    r[..., 0, 0] = cv * cw
    r[..., 0, 1] = -cv * sw
    r[..., 0, 2] = sv
    r[..., 1, 0] = cu * sw + su * sv * cw
    r[..., 1, 1] = cu * cw - su * sv * sw
    r[..., 1, 2] = -su * cv
    r[..., 2, 0] = su * sw - cu * sv * cw
    r[..., 2, 1] = su * cw + cu * sv * sw
    r[..., 2, 2] = cu * cv
    return r


def ati_rotation(rx: float, ry: float, rz: float, degrees: bool = True) -> np.ndarray:
    """The R of ATI's TTM for tool angles (Rx, Ry, Rz): (Rx·Ry·Rz)ᵀ, sensor -> tool axes."""
    if degrees:
        rx, ry, rz = math.radians(rx), math.radians(ry), math.radians(rz)
    return (rot_x(rx) @ rot_y(ry) @ rot_z(rz)).T


def _skew(d: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])


# --- counts, bias, magnitude ---------------------------------------------------------------


def counts_to_si(counts, counts_per_force: float, counts_per_torque: float) -> np.ndarray:
    """(..., 6) counts -> N and N·m (for a box whose units are N and N·m)."""
    c = np.asarray(counts, float)
    k = np.array([1 / counts_per_force] * 3 + [1 / counts_per_torque] * 3)
    return c * k


def tare(wrenches, gravity=None) -> np.ndarray:
    """Sensor offset from N samples taken out of contact (minus the tool gravity then, if given)."""
    w = np.asarray(wrenches, float).reshape(-1, 6)
    if len(w) == 0:
        raise ValueError("tare: no samples (need at least 1 out-of-contact sample)")
    off = w.mean(axis=0)
    if gravity is not None:
        off = off - np.asarray(gravity, float).reshape(-1, 6).mean(axis=0)
    return off


def magnitude(vectors) -> np.ndarray:
    """|F| of (..., 3) forces, or of the force part of (..., 6) wrenches."""
    v = np.asarray(vectors, float)
    return np.sqrt(np.sum(v[..., :3] ** 2, axis=-1))


# --- gravity --------------------------------------------------------------------------------


class GravityCompensation:
    """The tool's weight as seen by the sensor, for platform orientations (U V W, deg)."""

    def __init__(self, mass_kg: float, com_m, r_platform_sensor=None):
        self.mass_kg = float(mass_kg)
        self.com_m = np.asarray(com_m, float).reshape(3)
        self.r_ps = np.eye(3) if r_platform_sensor is None else np.asarray(r_platform_sensor)

    def wrench(self, uvw_deg) -> np.ndarray:
        """(..., 6) gravity wrench on the sensor (sensor frame) for (..., 3) orientations."""
        r_wp = pi_rotation(uvw_deg)
        r_ws = r_wp @ self.r_ps
        # F_g = R_wsᵀ·(m·g): the world-z row of R_ws, scaled
        f = self.mass_kg * np.einsum("...ji,j->...i", r_ws, GRAVITY_WORLD)
        t = np.cross(self.com_m, f)
        return np.concatenate([f, t], axis=-1)

    def compensate(self, wrenches, uvw_deg) -> np.ndarray:
        return np.asarray(wrenches, float) - self.wrench(uvw_deg)


# --- tool (tip) transform -----------------------------------------------------------------


class ToolTransform:
    """ATI's tool transform: F' = R·F, T' = R·(T − d × F); d in m (sensor coordinates)."""

    def __init__(self, rotation, d_m):
        self.r = np.asarray(rotation, float).reshape(3, 3)
        self.d = np.asarray(d_m, float).reshape(3)
        m = np.zeros((6, 6))
        m[:3, :3] = self.r
        m[3:, 3:] = self.r
        m[3:, :3] = -self.r @ _skew(self.d)
        self.matrix = m  # wrench' = matrix @ wrench
        self.matrix_t = np.ascontiguousarray(m.T)

    @classmethod
    def from_ati(cls, dx, dy, dz, rx, ry, rz, *, degrees: bool = True) -> ToolTransform:
        """ATI's six values: displacement (m) and angles, as the Net F/T and ATIDAQ take them."""
        return cls(ati_rotation(rx, ry, rz, degrees), (dx, dy, dz))

    def apply(self, wrenches) -> np.ndarray:
        return np.asarray(wrenches, float) @ self.matrix_t

    def inverse(self) -> ToolTransform:
        """The transform back: F = Rᵀ·F', T = Rᵀ·T' + d × F, i.e. new R = Rᵀ, new d = −R·d."""
        return ToolTransform(self.r.T, -self.r @ self.d)


class TipTransform(ToolTransform):
    """The ToolTransform from the sensor to the needle tip, built from [tool]."""

    @classmethod
    def from_tool(cls, tool: Mapping) -> TipTransform:
        axis = np.asarray(tool["needle_axis"], float)
        norm = np.linalg.norm(axis)
        if not norm > 0:
            raise ValueError(f"tool.needle_axis = {list(axis)}: must be a non-zero vector")
        z = axis / norm
        r_ps = pi_rotation(tool["sensor_rotation_deg"])
        ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = ref - (ref @ z) * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        r_pt = np.column_stack([x, y, z])  # tip axes in platform coordinates
        d_sensor_m = r_ps.T @ (z * float(tool["needle_length_mm"]) * 1e-3)
        return cls(r_pt.T @ r_ps, d_sensor_m)


# --- the whole chain --------------------------------------------------------------------------


class ForceChain:
    """Bias, gravity and the tip transform together; one fast path per sample for the safety.

    process(wrenches, uvw_deg) is the vectorised form. For the receive thread, set_pose() (at the
    pose rate) folds offset and gravity into one constant; process_one(wrench) is then one
    subtraction and one 6x6 product into preallocated buffers, and tip_force_magnitude() reads the
    result with no allocation.
    """

    def __init__(self, tip: ToolTransform, gravity: GravityCompensation | None = None):
        self.tip = tip
        self.gravity = gravity
        self.offset = np.zeros(6)
        self._b = np.zeros(6)  # offset + gravity at the current pose
        self._uvw = np.zeros(3)
        self._comp = np.zeros(6)
        self._out = np.zeros(6)
        self._m = tip.matrix
        self.set_pose((0.0, 0.0, 0.0))

    @classmethod
    def from_tool(cls, tool: Mapping) -> ForceChain:
        g = GravityCompensation(
            float(tool["mass_kg"]),
            np.asarray(tool["com_mm"], float) * 1e-3,
            pi_rotation(tool["sensor_rotation_deg"]),
        )
        return cls(TipTransform.from_tool(tool), g)

    def gravity_wrench(self, uvw_deg) -> np.ndarray:
        if self.gravity is None:
            return np.zeros(np.shape(uvw_deg)[:-1] + (6,))
        return self.gravity.wrench(uvw_deg)

    def set_tare(self, wrenches, uvw_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Offset from out-of-contact samples at orientation uvw_deg; returns it."""
        self.offset = tare(wrenches, self.gravity_wrench(uvw_deg))
        self.set_pose(self._uvw)
        return self.offset

    def set_pose(self, pose_or_uvw) -> None:
        """A pose (6: X Y Z U V W) or an orientation (3: U V W); used by process_one."""
        p = np.asarray(pose_or_uvw, float).reshape(-1)
        self._uvw = p[3:6] if len(p) == 6 else p[:3]
        self._b[:] = self.offset + self.gravity_wrench(self._uvw)

    def process(self, wrenches, uvw_deg=None) -> tuple[np.ndarray, np.ndarray]:
        """(compensated (..., 6) sensor frame, tip (..., 6)); uvw_deg (..., 3) or the set pose."""
        w = np.asarray(wrenches, float)
        g = self.gravity_wrench(self._uvw if uvw_deg is None else uvw_deg)
        comp = w - self.offset - g
        return comp, self.tip.apply(comp)

    def process_one(self, wrench) -> tuple[np.ndarray, np.ndarray]:
        """One sample at the set pose; the returned arrays are reused by the next call."""
        np.subtract(wrench, self._b, out=self._comp)
        np.dot(self._m, self._comp, out=self._out)
        return self._comp, self._out

    def tip_force_magnitude(self) -> float:
        o = self._out
        return math.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2])

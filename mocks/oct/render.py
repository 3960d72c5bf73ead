"""Synthetic swept-source OCT volumes of a phantom or tissue surface indented by the needle.

Per A-scan (x, y), along depth z, in log intensity (the scale an OCT shows), then quantised:

- above the surface: the noise floor (log of exponential intensity, fresh every frame);
- the surface: a bright specular peak with a Gaussian axial point-spread function (sigma ~1
  sample), so a maximum-intensity projection finds it;
- below it: single-scattering decay exp(-2 mu_t (z - z_s)) times fully developed speckle
  (|complex Gaussian|^2, axially correlated over the PSF), plus, in "tissue" mode, layers and
  inclusions of different backscatter; depth roll-off of the swept source on top.

The speckle and the structure belong to the material: they are one fixed random block per
(material, seed), a region of interest is a lateral window of it (roi_offset_mm, in whole pixels),
and the material moves with the surface. The needle's indentation is a smooth Gaussian dip around
the tip; the material under it is displaced downward by the dip depth times exp(-depth / 0.6 mm),
so the speckle and structure move, and deep structure less than shallow (the temporal signal the
4D models learn from is real). Lateral material motion and the needle itself are not rendered.

Speed: per volume this is a few whole-volume numpy passes. The depth-only profile is an oversampled
table is read through a strided view (one row copy per A-scan), the material is one gather, the
noise is a random window of a precomputed pool, everything is kept in quantiser counts, the
surface peak is written only in its few-sample band, and the last add casts to uint16.
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.lib.stride_tricks import as_strided
from scipy.ndimage import gaussian_filter1d

MATERIALS = ("phantom", "tissue")

# log-intensity levels (natural log of linear intensity, noise floor mean ~ -0.58)
_PEAK = 7.0  # surface reflection
_BULK = 3.4  # backscatter just below the surface
_LOW = -5.0  # lower bound of every term: keeps the quantiser free of clipping
_SCALE = 4500.0  # counts per log unit
_OFFSET = 6.0  # log units mapped to count 0
_OS = 8  # oversampling of the depth tables (1/8 sample surface positioning)
_DISPLACEMENT_DECAY_MM = 0.6
_MU_T = {"phantom": 1.6, "tissue": 2.2}  # attenuation coefficient, 1/mm
_LATERAL_MARGIN = 16  # pixels of material around the field of view (roi_offset range)


class Surface(NamedTuple):
    """What the OCT sees at one instant (mm; lateral positions from the centre of the FOV)."""

    indentation_mm: float = 0.0  # depth of the needle's dip below the resting surface
    tip_x_mm: float = 0.0
    tip_y_mm: float = 0.0
    roi_offset_mm: tuple[float, float] = (0.0, 0.0)  # which patch of material is imaged
    material: str = "phantom"  # "phantom" or "tissue"
    surface_depth_mm: float = 1.0  # resting surface depth in the field of view, at its centre
    tilt_deg: tuple[float, float] = (0.0, 0.0)  # surface slope along x and y


class Renderer:
    """Renders Surface -> uint16 volume; one per (shape, fov, seed); not thread-safe (own rng)."""

    def __init__(
        self,
        shape: tuple[int, int, int] = (32, 32, 430),
        fov_mm: tuple[float, float, float] = (3.0, 3.0, 3.5),
        seed: int = 0,
    ):
        self.shape = tuple(int(n) for n in shape)
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ValueError(f"shape = {shape}: must be 3 positive sizes")
        self.fov_mm = tuple(float(f) for f in fov_mm)
        self.seed = int(seed)
        nx, ny, nz = self.shape
        self.dz_mm = self.fov_mm[2] / nz
        self.dx_mm = self.fov_mm[0] / nx
        self.dy_mm = self.fov_mm[1] / ny
        self.x_mm = ((np.arange(nx) + 0.5) * self.dx_mm - self.fov_mm[0] / 2)[:, None]
        self.y_mm = ((np.arange(ny) + 0.5) * self.dy_mm - self.fov_mm[1] / 2)[None, :]
        self._rng = np.random.default_rng(self.seed + 7919)
        self._n = nx * ny * nz
        self._noise = self._noise_pool()
        self._zf = np.arange(nz, dtype=np.float32)
        self._decay = np.exp(-self._zf * self.dz_mm / _DISPLACEMENT_DECAY_MM).astype(np.float32)
        self._rolloff_q = (_SCALE * (_OFFSET - 0.6 * (self._zf / nz) ** 2)).astype(
            np.float32
        )  # quantiser offset with the depth roll-off folded in
        self._tables: dict[str, np.ndarray] = {}
        self._rois: dict[tuple[str, int, int], np.ndarray] = {}
        self._lm = 2 * nz + 8  # material depth samples: the FOV plus the deepest dip
        self._col_base = (np.arange(nx * ny, dtype=np.int32) * self._lm).reshape(nx, ny, 1)
        self._col_index = (np.arange(nx * ny, dtype=np.intp) * nz).reshape(nx, ny)
        self._band = np.arange(-3, 5)
        self._buf = np.empty(self.shape, dtype=np.float32)
        self._buf2 = np.empty(self.shape, dtype=np.float32)

    # -- precomputation ----------------------------------------------------------------------
    def _noise_pool(self) -> np.ndarray:
        n = self._n
        pool = np.log(self._rng.exponential(1.0, size=3 * n) + 1e-12)
        return (_SCALE * np.maximum(pool, _LOW)).astype(np.float32)

    def _profile_view(self, material: str) -> np.ndarray:
        """Strided view V[s, k] = table[s + OS*k] of the bulk depth profile (counts).

        Row s shifts the profile so that the surface sits at z = (span*OS - s) / OS samples.
        """
        if material in self._tables:
            return self._tables[material]
        nz = self.shape[2]
        span = 2 * nz  # surface positions -nz .. 2nz-1 samples are representable
        length = (span + 2 * nz) * _OS
        d = (np.arange(length, dtype=np.float64) - span * _OS) / _OS  # z - z_s, samples
        mu = _MU_T[material] * self.dz_mm
        bulk = _BULK - 2 * mu * np.maximum(d, 0) + np.minimum(0, 3.0 * d)  # steep onset
        t = (_SCALE * np.maximum(bulk, _LOW)).astype(np.float32)
        rows = length - _OS * (nz - 1)
        st = t.strides[0]
        view = as_strided(t, shape=(rows, nz), strides=(st, _OS * st), writeable=False)
        self._tables[material] = view
        return view

    def _material(self, material: str, ox: int, oy: int) -> np.ndarray:
        """Flat (nx*ny*lm) log reflectivity (speckle + structure) of one region of interest."""
        key = (material, ox, oy)
        m = self._rois.get(key)
        if m is None:
            block = _material_block(material, self.seed, self.shape, self.fov_mm)
            nx, ny, _ = self.shape
            mx, my = ox + _LATERAL_MARGIN, oy + _LATERAL_MARGIN
            m = (_SCALE * block[mx : mx + nx, my : my + ny]).astype(np.float32).ravel()
            if len(self._rois) >= 8:
                self._rois.pop(next(iter(self._rois)))
            self._rois[key] = m
        return m

    # -- per volume --------------------------------------------------------------------------
    def surface_samples(self, s: Surface) -> tuple[np.ndarray, np.ndarray]:
        """(surface depth, dip depth) per A-scan in samples: the truth a depth map should find."""
        tx, ty = (math.tan(math.radians(a)) for a in s.tilt_deg)
        z0 = s.surface_depth_mm + tx * self.x_mm + ty * self.y_mm
        ind = max(0.0, float(s.indentation_mm))
        width = 0.3 + 0.35 * ind
        r2 = (self.x_mm - s.tip_x_mm) ** 2 + (self.y_mm - s.tip_y_mm) ** 2
        dip = ind * np.exp(-r2 / (2 * width * width))
        zs = (z0 + dip) / self.dz_mm
        return zs, dip / self.dz_mm

    def render(self, s: Surface) -> np.ndarray:
        if s.material not in MATERIALS:
            raise ValueError(f"material = {s.material!r}: must be one of {MATERIALS}")
        nx, ny, nz = self.shape
        bulk_v = self._profile_view(s.material)
        zs, dip = self.surface_samples(s)
        span = 2 * nz
        zs = np.clip(zs, -nz + 1, span - 1)
        dip = np.clip(dip, 0, nz)
        rows = np.rint((span - zs) * _OS).astype(np.intp).ravel()
        ox = int(np.clip(round(s.roi_offset_mm[0] / self.dx_mm), -_LATERAL_MARGIN, _LATERAL_MARGIN))
        oy = int(np.clip(round(s.roi_offset_mm[1] / self.dy_mm), -_LATERAL_MARGIN, _LATERAL_MARGIN))
        mat = self._material(s.material, ox, oy)

        # material depth below the resting surface, in samples: zeta = (z - zs) + dip * (1 - g)
        # with the displacement fraction g = exp(-(z - zs) dz / L) = exp(zs dz / L) * decay[z],
        # capped at 1 (above the surface the material sample is irrelevant: noise wins there)
        c = (dip * np.exp(zs * self.dz_mm / _DISPLACEMENT_DECAY_MM)).astype(np.float32)
        a = self._buf
        np.multiply(c[:, :, None], self._decay, out=a)
        np.minimum(a, dip.astype(np.float32)[:, :, None], out=a)  # dip * g
        b = self._buf2
        np.subtract(self._zf, a, out=b)
        b += (dip - zs + 0.5).astype(np.float32)[:, :, None]
        np.clip(b, 0.0, self._lm - 0.5, out=b)
        idx = b.astype(np.int32)
        idx += self._col_base
        val = mat.take(idx.ravel()).reshape(self.shape)

        val += bulk_v[rows].reshape(self.shape)
        off = int(self._rng.integers(0, self._noise.size - self._n))
        np.maximum(val, self._noise[off : off + self._n].reshape(self.shape), out=val)
        self._surface_peak(val, zs)
        out = np.empty(self.shape, dtype=np.uint16)
        np.add(val, self._rolloff_q, out=out, casting="unsafe")
        return out

    def _surface_peak(self, val: np.ndarray, zs: np.ndarray) -> None:
        """The specular surface reflection: only a few samples per A-scan are bright enough to
        matter, so it is written in that band instead of as a whole-volume pass."""
        nz = self.shape[2]
        k = np.floor(zs).astype(np.intp)[..., None] + self._band  # (nx, ny, band)
        ok = (k >= 0) & (k < nz)
        peak = (_SCALE * (_PEAK - 0.5 * (k - zs[..., None]) ** 2)).astype(np.float32)
        flat = (self._col_index[..., None] + k)[ok]
        v = val.reshape(-1)
        v[flat] = np.maximum(v[flat], peak[ok])


def _material_block(
    material: str, seed: int, shape: tuple[int, ...], fov_mm: tuple[float, ...]
) -> np.ndarray:
    return _material_block_cached(material, int(seed), tuple(shape), tuple(fov_mm))


_block_lock = threading.Lock()


@lru_cache(maxsize=4)
def _material_block_cached(
    material: str, seed: int, shape: tuple[int, ...], fov_mm: tuple[float, ...]
) -> np.ndarray:
    """log reflectivity of a material patch larger than the FOV: speckle times structure."""
    nx, ny, nz = shape
    lm = 2 * nz + 8
    bx, by = nx + 2 * _LATERAL_MARGIN, ny + 2 * _LATERAL_MARGIN
    rng = np.random.default_rng([seed, MATERIALS.index(material)])
    re = rng.standard_normal((bx, by, lm), dtype=np.float32)
    im = rng.standard_normal((bx, by, lm), dtype=np.float32)
    gaussian_filter1d(re, 1.0, axis=2, output=re)
    gaussian_filter1d(im, 1.0, axis=2, output=im)
    inten = re * re + im * im
    inten /= inten.mean()
    logm = np.log(inten + 1e-6)
    if material == "tissue":
        dz = fov_mm[2] / nz
        zeta = np.arange(lm, dtype=np.float32) * dz  # mm below the resting surface
        layers = np.zeros(lm, dtype=np.float32)
        layers += 0.9 * ((zeta > 0.12) & (zeta < 0.30))  # a bright dermis-like band
        layers -= 0.8 * (zeta >= 0.55)  # a darker, less scattering deep layer
        logm += gaussian_filter1d(layers, 2.0)[None, None, :]
        xs = (np.arange(bx) - _LATERAL_MARGIN + 0.5) * fov_mm[0] / nx - fov_mm[0] / 2
        ys = (np.arange(by) - _LATERAL_MARGIN + 0.5) * fov_mm[1] / ny - fov_mm[1] / 2
        for _ in range(12):  # inclusions: vessels / ducts, dark ellipsoids
            cx = rng.uniform(xs[0], xs[-1])
            cy = rng.uniform(ys[0], ys[-1])
            cz = rng.uniform(0.2, 0.8)
            r = rng.uniform(0.08, 0.2)
            ex = ((xs - cx) / (2.5 * r))[:, None, None]
            ey = ((ys - cy) / r)[None, :, None]
            ez = ((zeta - cz) / (0.6 * r))[None, None, :]
            logm -= 1.8 * np.exp(-(ex**2 + ey**2 + ez**2) * 2.0).astype(np.float32)
    np.clip(logm, _LOW, 2.8, out=logm)
    logm.flags.writeable = False
    return logm


_default: dict[tuple, Renderer] = {}


def render(
    surface: Surface,
    shape: tuple[int, int, int] = (32, 32, 430),
    fov_mm: tuple[float, float, float] = (3.0, 3.0, 3.5),
    seed: int = 0,
) -> np.ndarray:
    """One volume (uint16, `shape`) of `surface`; keeps one Renderer per (shape, fov, seed)."""
    key = (tuple(shape), tuple(fov_mm), int(seed))
    with _block_lock:
        r = _default.get(key)
        if r is None:
            r = _default[key] = Renderer(shape, fov_mm, seed)
        return r.render(surface)

"""Small synthetic experiment files (schema 1, docs/design.md) for the model, training and
evaluation tests.

A surface dip whose depth follows a known force signal (the label): force -> indentation ->
OCT volume rendered by the mock OCT (`mocks.oct.render`, phantom material). Should that renderer be
unavailable, a small built-in phantom (bright surface peak, attenuation, speckle, noise floor)
stands in.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recorder.writer import ExperimentWriter

SHAPE = (32, 32, 430)
SURFACE_Z = 150  # depth sample of the flat surface
PX_PER_N = 120.0  # built-in phantom: dip depth in depth samples per newton
MM_PER_N = 0.8  # mock OCT: indentation in mm per newton (0.5 N -> 0.4 mm, about 50 samples)


def force_signal(n: int, seed: int) -> np.ndarray:
    """A smooth push-and-release force in N (0 .. about 0.5 N)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 60.0
    f = 0.25 * (1 - np.cos(2 * np.pi * t * rng.uniform(0.4, 0.8) + rng.uniform(0, 1)))
    return (f + 0.05 * np.sin(2 * np.pi * t * 2.1)).clip(0, None).astype(np.float32)


def render(force: float, rng: np.random.Generator, seed: int = 0) -> np.ndarray:
    """One (32, 32, 430) uint16 volume of the surface indented in proportion to `force`."""
    try:
        from mocks.oct.render import Surface
        from mocks.oct.render import render as mock_render
    except ImportError:
        return render_builtin(force, rng)
    return mock_render(Surface(indentation_mm=MM_PER_N * force), SHAPE, seed=seed)


def render_builtin(force: float, rng: np.random.Generator, shape=SHAPE) -> np.ndarray:
    """A (32, 32, 430) uint16 volume with a Gaussian dip of depth PX_PER_N * force."""
    nx, ny, nz = shape
    x, y = np.meshgrid(np.arange(nx) - 15.5, np.arange(ny) - 15.5, indexing="ij")
    zs = SURFACE_Z + PX_PER_N * force * np.exp(-(x**2 + y**2) / (2 * 6.0**2))
    z = np.arange(nz)[None, None, :]
    below = z - zs[..., None]
    signal = np.where(below >= 0, np.exp(-below / 40.0), 0.0) + 3.0 * np.exp(-(below**2) / 2.0)
    speckle = rng.exponential(1.0, size=shape)
    intensity = signal * speckle + 0.05 * rng.random(shape)
    db = 10 * np.log10(intensity + 1e-3)
    return ((db + 30) / 40 * 65535).clip(0, 65535).astype(np.uint16)


def write_experiment(path: Path, n: int = 40, seed: int = 0, invalid=()) -> Path:
    """An experiment file of `n` volumes; labels at the indices in `invalid` are marked invalid.

    Written by the recorder's own writer, so it is a whole schema-1 file (no wrench or pose rows:
    the models read volumes and labels only) that the reader accepts as any recorded one.
    """
    rng = np.random.default_rng(seed)
    force = force_signal(n, seed)
    valid = np.ones(n, dtype=bool)
    valid[list(invalid)] = False
    w = ExperimentWriter(
        path,
        session_id="model-data",
        experiment_index=seed,
        rig_config_text="",
        trajectory_json="{}",
        software_version="test",
        volume_shape=SHAPE,
    )
    for i in range(n):
        t_ns = i * 16_666_667
        w.append_volume(i, t_ns, t_ns, render(float(force[i]), rng, seed))
        f = float(force[i]) if valid[i] else float("nan")
        w.append_label(f, (0.0, 0.0, f), bool(valid[i]))
    w.close("complete")
    return path


def write_experiments(folder: Path, count: int = 3, n: int = 40) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    return [write_experiment(folder / f"exp-{i:03d}.h5", n, seed=i) for i in range(count)]

"""The paper's input representations from raw OCT volumes (pure numpy/torch, no file I/O).

- downsample_depth: 430 -> 32 cubic interpolation along depth. By definition it is
  scipy.ndimage.zoom(volume, (1, 1, depth / n), order=3) (spline prefilter, mode "constant").
  Zoom by 1 on the lateral axes leaves them untouched and the spline along depth is linear in the
  data, so the whole operation is one fixed (n -> depth) matrix W along the last axis: W is built
  once by zooming the identity (the response to each unit impulse) and cached, and a volume or a
  batch (N, 32, 32, 430) becomes one matrix product (numpy or torch). Like zoom on an integer
  volume (which rounds into the input's dtype), the spline's over- and undershoot at sharp edges is
  clipped to the integer type's range; the result stays float32, unrounded.
- normalize_minmax: per volume to [0, 1] (the original code's; a constant volume maps to 0).
- depth_map: index of the maximum along depth at full depth resolution (maximum-intensity
  projection), scaled as index / (n_depth - 1), so 0 is the first sample and 1 the last.
- pseudo_volume: one voxel = 1 per A-scan, at depth round(d * (depth - 1)) of the depth map d.
- model_frame: THE map from raw uint16 volumes to a model's frames, one representation at a
  time ("volume", "pseudo", "depth" and their single-frame forms "volume1", ...), used both by the
  training datasets (inference.data) and by the streaming estimator (inference.runtime), so the
  two cannot drift apart.
- windows: sequence windows (history p, horizon f) that never cross an experiment.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

import numpy as np
from scipy import ndimage

_W: dict[tuple[int, int], np.ndarray] = {}
_W_torch: dict[tuple, object] = {}
_lock = threading.Lock()


def depth_matrix(n_in: int, depth: int = 32) -> np.ndarray:
    """(n_in, depth) float64 W with zoom(v, depth/n_in, order=3) == v @ W for any 1-D v."""
    key = (int(n_in), int(depth))
    with _lock:
        w = _W.get(key)
        if w is None:
            if n_in < 1 or depth < 1:
                raise ValueError(f"n_in = {n_in}, depth = {depth}: both must be >= 1")
            eye = np.eye(n_in, dtype=np.float64)
            w = ndimage.zoom(eye, (1, depth / n_in), order=3)
            if w.shape != (n_in, depth):
                raise ValueError(f"zoom of {n_in} samples by {depth}/{n_in} gave {w.shape[1]}")
            # the prefilter's tail decays geometrically: below 1e-12 it changes nothing visible,
            # but as float32 denormals it would slow every product tenfold
            w[np.abs(w) < 1e-12] = 0.0
            w.flags.writeable = False
            _W[key] = w
        return w


def downsample_depth(volume, depth: int = 32):
    """Cubic downsampling of the last axis to `depth` samples (float32; any leading axes).

    A torch tensor goes to downsample_depth_torch (same device, float32).
    """
    if not isinstance(volume, np.ndarray):
        return downsample_depth_torch(volume, depth)
    w = _depth_matrix32(volume.shape[-1], depth)
    out = np.ascontiguousarray(volume, dtype=np.float32) @ w
    if np.issubdtype(volume.dtype, np.integer):
        info = np.iinfo(volume.dtype)
        np.clip(out, info.min, info.max, out=out)
    return out


_W32: dict[tuple[int, int], np.ndarray] = {}


def _depth_matrix32(n_in: int, depth: int) -> np.ndarray:
    w = _W32.get((n_in, depth))
    if w is None:
        w = _W32[(n_in, depth)] = depth_matrix(n_in, depth).astype(np.float32)
    return w


def downsample_depth_torch(volume, depth: int = 32):
    """Torch form of downsample_depth: (..., n) -> (..., depth), float32, on volume's device."""
    import torch

    limits = None
    if not isinstance(volume, torch.Tensor):
        if np.issubdtype(volume.dtype, np.integer):
            limits = (np.iinfo(volume.dtype).min, np.iinfo(volume.dtype).max)
        volume = torch.from_numpy(np.ascontiguousarray(volume, dtype=np.float32))
    elif not volume.dtype.is_floating_point:
        limits = (torch.iinfo(volume.dtype).min, torch.iinfo(volume.dtype).max)
    n = volume.shape[-1]
    key = (n, depth, volume.device)
    w = _W_torch.get(key)
    if w is None:
        w = torch.from_numpy(depth_matrix(n, depth).astype(np.float32)).to(volume.device)
        _W_torch[key] = w
    if volume.dtype != torch.float32:
        volume = volume.to(torch.float32)
    out = volume @ w
    if limits is not None:
        out.clamp_(*limits)
    return out


def normalize_minmax(volume, axes: int = 3):
    """Each volume (the last `axes` axes) to [0, 1]; constant volumes become 0 (numpy or torch)."""
    dims = tuple(range(-axes, 0))
    if isinstance(volume, np.ndarray):
        v = volume.astype(np.float32, copy=False)
        lo = v.min(axis=dims, keepdims=True)
        span = v.max(axis=dims, keepdims=True) - lo
        return ((v - lo) / np.where(span > 0, span, 1)).astype(np.float32)
    import torch

    v = volume.to(torch.float32)
    lo = v.amin(dim=dims, keepdim=True)
    span = v.amax(dim=dims, keepdim=True) - lo
    return (v - lo) / torch.where(span > 0, span, torch.ones_like(span))


def depth_map(volume: np.ndarray) -> np.ndarray:
    """(..., h, w, n) -> (..., h, w) float32: argmax along depth / (n - 1), in [0, 1]."""
    n = volume.shape[-1]
    idx = np.argmax(volume, axis=-1)
    return (idx / max(n - 1, 1)).astype(np.float32)


def pseudo_volume(dmap: np.ndarray, depth: int = 32) -> np.ndarray:
    """(..., h, w) depth map in [0, 1] -> (..., h, w, depth) float32, one 1 per A-scan."""
    d = np.asarray(dmap, dtype=np.float64)
    if d.size and (np.nanmin(d) < 0 or np.nanmax(d) > 1):
        raise ValueError(f"depth map values {np.nanmin(d)}..{np.nanmax(d)}: must be in [0, 1]")
    k = np.rint(d * (depth - 1)).astype(np.intp)
    out = np.zeros(d.shape + (depth,), dtype=np.float32)
    np.put_along_axis(out, k[..., None], 1.0, axis=-1)
    return out


REPRESENTATIONS = ("volume", "pseudo", "depth", "volume1", "pseudo1", "depth1")


def base_representation(representation: str) -> str:
    """ "volume1" -> "volume" and so on; ValueError for a name that is not a representation."""
    if representation not in REPRESENTATIONS:
        raise ValueError(
            f"representation {representation!r} is not one of {', '.join(REPRESENTATIONS)}"
        )
    return representation.removesuffix("1")


def _volume_frames(raw: np.ndarray, depth: int) -> np.ndarray:
    """Downsampled, min-max normalised volumes; one volume at a time, so a frame is the same bits
    whether it came alone (the estimator) or inside a batch (the dataset's chunks)."""
    if raw.ndim == 3:
        return normalize_minmax(downsample_depth(raw, depth=depth))
    out = np.empty((*raw.shape[:-1], depth), dtype=np.float32)
    flat, dst = raw.reshape(-1, *raw.shape[-3:]), out.reshape(-1, *out.shape[-3:])
    for k in range(len(flat)):
        dst[k] = normalize_minmax(downsample_depth(flat[k], depth=depth))
    return out


def model_frame(raw, representation: str, depth: int = 32, device=None):
    """Raw OCT volumes (..., H, W, n_depth) (one volume or a batch; uint16 as recorded) -> the
    model frames of `representation` (float32):

    - "volume", "volume1": 430 -> `depth` cubic downsampling, then per-volume min-max, (..., H, W,
      depth);
    - "depth", "depth1": the full-depth depth map, (..., H, W), in [0, 1];
    - "pseudo", "pseudo1": the pseudo volume of that depth map, (..., H, W, depth).

    The single-frame forms map a volume as their base does (a model takes the newest frame).
    Numpy in, numpy out, bit for bit the same for a volume alone or in a batch. With a torch
    `device` other than the CPU, volumes are downsampled there (torch form of the same operator,
    the cubic overshoot clipped to the raw integer range as on the CPU) and a tensor on `device`
    comes back; depth maps and pseudo volumes are computed in numpy and moved there.
    """
    base = base_representation(representation)
    on_device = device is not None and getattr(device, "type", str(device)) != "cpu"
    if base == "volume" and on_device:
        import torch

        src = np.asarray(raw)
        x = torch.from_numpy(np.ascontiguousarray(src, dtype=np.float32)).to(device)
        y = downsample_depth_torch(x, depth=depth)
        if np.issubdtype(src.dtype, np.integer):
            info = np.iinfo(src.dtype)
            y = y.clamp_(info.min, info.max)
        return normalize_minmax(y)
    raw = np.asarray(raw)
    if base == "volume":
        out = _volume_frames(raw, depth)
    else:
        out = depth_map(raw)
        if base == "pseudo":
            out = pseudo_volume(out, depth=depth)
    out = np.ascontiguousarray(out, dtype=np.float32)
    if on_device:
        import torch

        return torch.from_numpy(out).to(device)
    return out


class Windows(NamedTuple):
    inputs: np.ndarray  # (W, history) global frame indices, oldest first
    targets: np.ndarray  # (W,) global index of the target frame (newest input + horizon)
    experiment: np.ndarray  # (W,) which experiment each window comes from


def windows(n_frames, history: int, horizon: int = 0) -> Windows:
    """All windows of `history` consecutive frames and the target `horizon` frames after the
    newest one, inside one experiment each. n_frames: one length or a sequence of lengths (the
    experiments concatenated in order; indices are into that concatenation)."""
    if history < 1:
        raise ValueError(f"history = {history}: must be >= 1")
    if horizon < 0:
        raise ValueError(f"horizon = {horizon}: must be >= 0")
    lengths = [int(n_frames)] if np.isscalar(n_frames) else [int(n) for n in n_frames]
    if any(n < 0 for n in lengths):
        raise ValueError(f"n_frames = {lengths}: lengths must be >= 0")
    inputs, targets, exps = [], [], []
    start = 0
    steps = np.arange(history - 1, -1, -1)
    for e, n in enumerate(lengths):
        newest = np.arange(history - 1, n - horizon) + start
        inputs.append(newest[:, None] - steps[None, :])
        targets.append(newest + horizon)
        exps.append(np.full(len(newest), e))
        start += n
    return Windows(
        np.concatenate(inputs).astype(np.int64).reshape(-1, history),
        np.concatenate(targets).astype(np.int64),
        np.concatenate(exps).astype(np.int64),
    )

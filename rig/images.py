"""The display's picture of a volume: the B-scan through the needle and the surface depth map.

The session publishes one `image` bus message about every 1/IMAGE_HZ s (rig.fanout) instead of
the display reading the 60 Hz volume stream itself: 27 KB per image at 10 Hz instead of 880 KB per
volume at 60 Hz through the session's PUB socket and into the display (docs/display.md has the
measured cost of both).

A volume is (x, y, depth) uint16 in log intensity, the surface its brightest sample per A-scan (a
maximum-intensity projection finds it, docs/oct-stream.md). The depth map is that sample's index
per (x, y) (the argmax of inference.preprocess.depth_map, unscaled); the needle's dip is where the surface lies deepest below the plane fitted to the map
(the tool tilts the phantom's surface), and its row y is the B-scan shown. Without a dip deeper
than DIP_MIN_SAMPLES the centre row is shown.

Payload (one uint16 array, shape (nx, nz + ny)): columns [0, nz) are the B-scan at `needle_y`
scaled to 0..255, columns [nz, nz + ny) the depth map (sample indices < nz); header `frame_index`,
`t_ns` (the volume's), `needle_y`, `bscan_width` = nz, `dip_samples`.
"""

from __future__ import annotations

import base64
import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from rig.messages import MalformedMessage, Message

IMAGE_HZ = 10.0  # images per second published by the session (the display shows each)
DIP_MIN_SAMPLES = 2.0  # a dip shallower than this below the fitted surface is no needle


class NeedleImage(NamedTuple):
    frame_index: int
    t_ns: int
    needle_y: int
    dip_samples: float
    bscan: np.ndarray  # (nx, nz) uint8: the B-scan through the needle, x by depth
    depth: np.ndarray  # (nx, ny) uint16: the surface's depth sample per A-scan


@lru_cache(maxsize=4)
def _plane_fit(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """The design matrix of a plane over the (x, y) grid and its pseudo-inverse (per shape)."""
    x, y = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64),
                       indexing="ij")  # fmt: skip
    a = np.column_stack([x.ravel(), y.ravel(), np.ones(nx * ny)])
    return a, np.linalg.pinv(a)


def needle_image(data: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
    """(B-scan uint8 (nx, nz), depth map uint16 (nx, ny), needle row y, dip in samples)."""
    if data.ndim != 3 or min(data.shape) < 1:
        raise ValueError(f"volume shape {list(data.shape)}: must be (x, y, depth)")
    nx, ny, nz = data.shape
    depth = data.argmax(axis=2).astype(np.uint16)
    a, pinv = _plane_fit(nx, ny)
    d = depth.ravel().astype(np.float64)
    residual = (d - a @ (pinv @ d)).reshape(nx, ny)
    i = int(residual.argmax())
    dip = float(residual.flat[i])
    y = i % ny if dip >= DIP_MIN_SAMPLES else ny // 2
    b = data[:, y, :].astype(np.float32)
    lo, hi = float(b.min()), float(b.max())
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    bscan = ((b - lo) * scale).astype(np.uint8)
    return bscan, depth, y, dip


def encode_image(frame_index: int, t_ns: int, data: np.ndarray) -> tuple[dict, np.ndarray]:
    """The `image` topic's header and payload for one volume (rig.fanout publishes them)."""
    bscan, depth, y, dip = needle_image(data)
    payload = np.concatenate([bscan.astype(np.uint16), depth], axis=1)
    header = {
        "t_ns": int(t_ns),
        "frame_index": int(frame_index),
        "needle_y": int(y),
        "bscan_width": int(bscan.shape[1]),
        "dip_samples": round(dip, 2) if math.isfinite(dip) else 0.0,
    }
    return header, payload


def decode_image(msg: Message) -> NeedleImage:
    """An `image` bus message as a NeedleImage; MalformedMessage for values the format forbids
    (rig.messages has checked the header and the payload's dtype and layout already)."""
    h, arr = msg.header, msg.array
    if msg.topic != "image" or arr is None:
        raise MalformedMessage("parts", f"topic {msg.topic!r}: not an image with its payload")
    w = int(h["bscan_width"])
    bscan, depth = arr[:, :w], arr[:, w:]
    if bscan.size and int(bscan.max()) > 255:
        raise MalformedMessage("field", f"image B-scan value {int(bscan.max())}: must be 0..255")
    if depth.size and int(depth.max()) >= w:
        raise MalformedMessage(
            "field", f"image depth value {int(depth.max())}: must be < bscan_width {w}"
        )
    return NeedleImage(int(h["frame_index"]), int(h["t_ns"]), int(h["needle_y"]),
                       float(h.get("dip_samples", 0.0)), bscan.astype(np.uint8),
                       np.ascontiguousarray(depth))  # fmt: skip


def page_image(img: NeedleImage, epoch_ns: int, now_ns: int) -> dict:
    """The websocket message for the page: both pictures as base64 bytes (row-major, x rows),
    the frame index, its time on the display's clock and its age at sending."""
    depth8 = np.minimum(img.depth.astype(np.uint32) * 255 // max(1, img.bscan.shape[1] - 1), 255)
    return {
        "type": "image",
        "frame_index": img.frame_index,
        "t": round((img.t_ns - epoch_ns) / 1e9, 4),
        "age_s": round((now_ns - img.t_ns) / 1e9, 4),
        "needle_y": img.needle_y,
        "dip_samples": img.dip_samples,
        "bscan": {
            "rows": int(img.bscan.shape[0]),
            "cols": int(img.bscan.shape[1]),
            "b64": base64.b64encode(np.ascontiguousarray(img.bscan).tobytes()).decode(),
        },
        "depth": {
            "rows": int(img.depth.shape[0]),
            "cols": int(img.depth.shape[1]),
            "max": int(img.bscan.shape[1]),
            "b64": base64.b64encode(depth8.astype(np.uint8).tobytes()).decode(),
        },
    }

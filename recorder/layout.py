"""The layout of an experiment file, schema 1 (docs/design.md): every dataset, its type, row
shape and units, grouped into the streams that are appended together. The writer creates exactly
these; the reader checks and reads exactly these.
"""

from __future__ import annotations

from typing import Any

import numpy as np

SCHEMA = 1
# 1.1 adds NeXus annotations (NX_class, @default, an NXdata of tip force against time, dimension
# scales, parsable units, the voxel size) and two derived wrench columns; nothing of 1.0 moved.
# 1.2 adds the root attribute `calibration` (ATTRS_ADDED_IN_MINOR).
SCHEMA_MINOR = 2
EVENT_DTYPE = np.dtype([("t_ns", "<i8"), ("kind", "S32"), ("detail", "S480")])
COMPRESSIONS = ("lzf", "gzip", "none", "blosc-lz4", "blosc-zstd")  # blosc-*: needs hdf5plugin

# path -> (dtype, row shape or None for the volume, units: one unit a units library parses, or
# one per column)
ROW_CHUNK = 4096
LAYOUT: dict[str, tuple[Any, tuple[int, ...] | None, str | tuple[str, ...]]] = {
    "oct/volume": ("u2", None, "counts"),
    "oct/t_ns": ("i8", (), "ns"),
    "oct/t_recv_ns": ("i8", (), "ns"),
    "oct/frame_index": ("i8", (), "1"),
    "force/counts": ("i4", (6,), "counts"),
    "force/status": ("u4", (), "1"),
    "force/rdt_sequence": ("u4", (), "1"),
    "force/ft_sequence": ("u4", (), "1"),
    "force/t_ns": ("i8", (), "ns"),
    "force/t_recv_ns": ("i8", (), "ns"),
    "force/wrench": ("f8", (6,), ("N", "N", "N", "N*m", "N*m", "N*m")),
    "force/tip": ("f8", (3,), "N"),
    "force/tip_magnitude": ("f8", (), "N"),
    "force/time_s": ("f8", (), "s"),
    "hexapod/pose": ("f8", (6,), ("mm", "mm", "mm", "deg", "deg", "deg")),
    "hexapod/t_ns": ("i8", (), "ns"),
    "hexapod/target": ("f8", (6,), ("mm", "mm", "mm", "deg", "deg", "deg")),
    "label/force": ("f4", (), "N"),
    "label/force_vector": ("f4", (3,), "N"),
    "label/valid": ("?", (), "1"),
    "estimate/seq": ("i8", (), "1"),
    "estimate/t_ns": ("i8", (), "ns"),
    "estimate/frame_index": ("i8", (), "1"),
    "estimate/horizon": ("i4", (), "1"),
    "estimate/force": ("f4", (), "N"),
    "estimate/latency_ns": ("i8", (), "ns"),
    "estimate/t_recv_ns": ("i8", (), "ns"),
    "events": (EVENT_DTYPE, (), "ns"),
}
STREAMS = {
    "volume": ("oct/frame_index", "oct/t_ns", "oct/t_recv_ns", "oct/volume"),
    "label": ("label/force", "label/force_vector", "label/valid"),
    "wrench": (
        "force/t_ns", "force/t_recv_ns", "force/rdt_sequence", "force/ft_sequence",
        "force/status", "force/counts", "force/wrench", "force/tip", "force/tip_magnitude",
        "force/time_s",
    ),
    "pose": ("hexapod/t_ns", "hexapod/pose", "hexapod/target"),
    "estimate": (
        "estimate/seq", "estimate/t_ns", "estimate/frame_index", "estimate/horizon",
        "estimate/force", "estimate/latency_ns", "estimate/t_recv_ns",
    ),
    "event": ("events",),
}  # fmt: skip
NOTES = {
    "force/wrench": "sensor frame, SI, bias and tool gravity removed",
    "force/tip": "needle-tip frame (z along the needle, x from platform x; recorder.transform)",
    "oct/volume": "OCT intensity; axes x, y, depth (voxel_size_mm)",
    "force/tip_magnitude": "|force/tip|, the tip force the limit is checked against",
    "force/time_s": "force/t_ns from the experiment's start (root created_monotonic_ns), in s",
    "events": "units of the t_ns field",
    "label/force": "tip force magnitude at each volume's t_ns; NaN where invalid",
    "oct/t_ns": "de-jittered host time of the middle of the acquisition window",
    "estimate/seq": "the estimator's own sequence number (a jump: estimates lost on the bus)",
    "estimate/t_ns": "t_ns of the newest volume the estimate used (/oct/t_ns)",
    "estimate/frame_index": "frame index of that volume (/oct/frame_index)",
    "estimate/horizon": "f, in frames: the estimate is for the time of frame frame_index + f",
    "estimate/force": "estimated (horizon 0) or predicted (horizon > 0) tip force magnitude",
    "estimate/latency_ns": "from the volume's publish on the bus to the estimate's publish",
    "estimate/t_recv_ns": "host time the session received the estimate",
}

# Datasets added after 1.0: a file without them is still schema 1 (read as absent).
ADDED_IN_MINOR = {"force/tip_magnitude": 1, "force/time_s": 1}
# Root attributes added after 1.0 (a file without one reads as its default). `calibration`: JSON
# of the calibrations applied to this experiment's config (rig calibrate / rig session
# --calibrate), one object per calibration with its values and `date_utc`; "{}" when none.
ATTRS_ADDED_IN_MINOR = {"calibration": 2}

# NeXus classes of the schema-1 groups, and each stream's time axis (its dimension scale).
NX_CLASS = {
    "oct": "NXdetector",
    "force": "NXcollection",
    "hexapod": "NXpositioner",
    "label": "NXcollection",
    "estimate": "NXcollection",
}
TIME_AXIS = {
    "volume": "oct/t_ns",
    "label": "oct/t_ns",
    "wrench": "force/t_ns",
    "pose": "hexapod/t_ns",
    "estimate": "estimate/t_ns",
}

"""NeXus annotations on an experiment file, so a NeXus viewer (h5web, silx, NeXpy) plots it at once.

Nothing of schema 1 moves: the groups get their `NX_class`, the root and an `/entry` (NXentry)
get `@default`, and `/entry` reaches the data through hard links (the same objects under a second
name): `/entry/instrument/{oct, force_sensor, hexapod}`, `/entry/label`, `/entry/estimate` and the
default plot `/entry/tip_force` (NXdata: `|F_tip|` against time in seconds from the experiment's
start). Every stream's datasets are tied to its time axis by HDF5 dimension scales (`t_ns`; the
wrench stream's `time_s` too), and the volume carries its voxel size from `[oct] fov_mm`. All of
it is written when the file is created, before SWMR starts (SWMR forbids new objects later).
"""

from __future__ import annotations

import tomllib

import h5py
import numpy as np

from recorder.layout import NX_CLASS, STREAMS, TIME_AXIS


def voxel_size_mm(rig_config_text: str, volume_shape: tuple[int, ...]) -> list[float] | None:
    """[x, y, depth] mm per voxel from the config's `[oct] fov_mm`, or None when it has none."""
    try:
        fov = tomllib.loads(rig_config_text or "").get("oct", {}).get("fov_mm")
    except tomllib.TOMLDecodeError:
        return None
    if not isinstance(fov, list) or len(fov) != len(volume_shape):
        return None
    return [float(f) / n for f, n in zip(fov, volume_shape, strict=True)]


def annotate_nexus(f: h5py.File, rig_config_text: str, volume_shape: tuple[int, ...]) -> None:
    f.attrs["NX_class"] = "NXroot"
    f.attrs["default"] = "entry"
    for group, nx_class in NX_CLASS.items():
        f[group].attrs["NX_class"] = nx_class
    _dimension_scales(f)
    vox = voxel_size_mm(rig_config_text, volume_shape)
    if vox is not None:
        f["oct/volume"].attrs["voxel_size_mm"] = vox
        f["oct/volume"].attrs["axes"] = ["x", "y", "depth"]

    entry = f.create_group("entry")
    entry.attrs["NX_class"] = "NXentry"
    entry.attrs["default"] = "tip_force"
    entry["start_time"] = str(f.attrs["created_utc"])
    instrument = entry.create_group("instrument")
    instrument.attrs["NX_class"] = "NXinstrument"
    instrument["oct"] = f["oct"]
    instrument["force_sensor"] = f["force"]
    instrument["hexapod"] = f["hexapod"]
    entry["label"] = f["label"]
    entry["estimate"] = f["estimate"]
    sample = entry.create_group("sample")
    sample.attrs["NX_class"] = "NXsample"
    sample.attrs["description"] = "the phantom or tissue the needle indents"

    plot = entry.create_group("tip_force")
    plot.attrs["NX_class"] = "NXdata"
    plot.attrs["signal"] = "tip_force"
    plot.attrs["axes"] = ["time"]
    plot.attrs["time_indices"] = np.int32(0)
    plot["tip_force"] = f["force/tip_magnitude"]
    plot["time"] = f["force/time_s"]
    f["force/tip_magnitude"].attrs["long_name"] = "needle-tip force |F_tip| (N)"
    f["force/time_s"].attrs["long_name"] = "time from the experiment's start (s)"


def _dimension_scales(f: h5py.File) -> None:
    for stream, axis in TIME_AXIS.items():
        t = f[axis]
        if not t.is_scale:
            t.make_scale("t_ns")
        for name in STREAMS[stream]:
            if name not in (axis, "force/time_s"):  # a scale cannot have scales of its own
                f[name].dims[0].attach_scale(t)
    seconds = f["force/time_s"]
    seconds.make_scale("time_s")
    for name in STREAMS["wrench"]:
        if name not in ("force/time_s", "force/t_ns"):
            f[name].dims[0].attach_scale(seconds)

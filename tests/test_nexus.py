"""Experiment files as a NeXus viewer and a units library see them (schema 1.1), and schema 1.0
files still read."""

from __future__ import annotations

import h5py
import numpy as np
import pint
import pytest
from _recorder_helpers import make_writer
from nexusformat.nexus import nxload

from recorder import open_experiment
from recorder.layout import ADDED_IN_MINOR, LAYOUT, SCHEMA_MINOR
from rig.config import load

SHAPE = (32, 32, 430)


@pytest.fixture
def recorded(tmp_path):
    """A closed file with 50 wrench rows of a known tip force and 5 volumes."""
    path = tmp_path / "exp-000.h5"
    w = make_writer(path, volume_shape=SHAPE, rig_config_text=load().text)
    t0 = w._t0_ns
    k = np.arange(50)
    tip = np.stack([0.01 * k, -0.02 * k, 0.5 + 0.001 * k], axis=1)
    t = t0 + 1_000_000_000 + k * 2_000_000
    w.append_wrenches(t, t + 400_000, k + 1, k + 100, [0] * 50, np.zeros((50, 6), int),
                      np.zeros((50, 6)), tip)  # fmt: skip
    for i in range(5):
        tv = t0 + 1_000_000_000 + i * 16_666_667
        w.append_volume(i, tv, tv + 1_000_000, np.full(SHAPE, i, np.uint16))
        w.append_label(0.5, [0.0, 0.0, 0.5], True)
    w.close("complete")
    return path, t0, t, tip


def test_the_default_plot_of_a_recorded_file_is_tip_force_against_seconds(recorded):
    path, t0, t, tip = recorded
    root = nxload(str(path))
    plot = root.plottable_data  # follows @default: root -> entry -> tip_force
    assert plot.nxname == "tip_force" and plot.nxclass == "NXdata"
    assert plot.nxsignal.nxname == "tip_force"
    assert [a.nxname for a in plot.nxaxes] == ["time"]
    np.testing.assert_allclose(plot.nxsignal.nxdata, np.linalg.norm(tip, axis=1))
    np.testing.assert_allclose(plot.nxaxes[0].nxdata, (t - t0) / 1e9)
    assert plot.nxsignal.attrs["units"] == "N" and plot.nxaxes[0].attrs["units"] == "s"
    assert root["entry"].nxclass == "NXentry"
    assert root["entry/instrument"].nxclass == "NXinstrument"
    assert root["entry/instrument/oct"].nxclass == "NXdetector"
    assert root["entry/instrument/hexapod"].nxclass == "NXpositioner"


def test_every_units_attribute_parses_with_a_units_library(recorded):
    ureg = pint.UnitRegistry()
    with h5py.File(recorded[0], "r") as f:
        units = {name: f[name].attrs["units"] for name in LAYOUT}  # every dataset has one
        f.visititems(
            lambda n, o: units.update({n: o.attrs["units"]}) if "units" in o.attrs else None
        )
    for u in units.values():
        for one in [u] if isinstance(u, str) else list(u):
            ureg.parse_units(
                one.decode() if isinstance(one, bytes) else one
            )  # raises if not a unit
    wrench = [x.decode() if isinstance(x, bytes) else x for x in units["force/wrench"]]
    assert [ureg.parse_units(x).dimensionality for x in wrench[:3]] == [
        ureg.newton.dimensionality
    ] * 3
    assert ureg.parse_units(wrench[3]) == ureg.parse_units("N*m")


def test_each_stream_is_tied_to_its_time_axis_by_dimension_scales(recorded):
    with h5py.File(recorded[0], "r") as f:
        assert f["force/t_ns"].is_scale and f["force/time_s"].is_scale and f["oct/t_ns"].is_scale
        tip_scales = {s.name for s in f["force/tip"].dims[0].values()}
        assert tip_scales == {"/force/t_ns", "/force/time_s"}
        assert {s.name for s in f["oct/volume"].dims[0].values()} == {"/oct/t_ns"}
        assert {s.name for s in f["label/force"].dims[0].values()} == {"/oct/t_ns"}
        assert {s.name for s in f["hexapod/pose"].dims[0].values()} == {"/hexapod/t_ns"}
        assert {s.name for s in f["estimate/force"].dims[0].values()} == {"/estimate/t_ns"}


def test_the_volume_carries_its_voxel_size_from_the_field_of_view(recorded):
    fov = load()["oct"]["fov_mm"]
    with h5py.File(recorded[0], "r") as f:
        vox = f["oct/volume"].attrs["voxel_size_mm"]
        assert int(f.attrs["schema"]) == 1 and int(f.attrs["schema_minor"]) == SCHEMA_MINOR >= 1
    np.testing.assert_allclose(vox, [a / n for a, n in zip(fov, SHAPE, strict=True)])


def test_the_entry_links_are_the_schema_1_datasets_not_copies(recorded):
    with h5py.File(recorded[0], "r") as f:
        assert f["entry/instrument/force_sensor/tip"] == f["force/tip"]
        assert f["entry/tip_force/time"] == f["force/time_s"]
        assert f["entry/label/force"] == f["label/force"]


def test_a_schema_1_0_file_without_the_additions_still_reads_with_derived_columns(
    recorded, tmp_path
):
    path, t0, t, tip = recorded
    old = tmp_path / "old.h5"
    with h5py.File(path, "r") as src, h5py.File(old, "w") as dst:
        for k, v in src.attrs.items():
            if k not in ("schema_minor", "NX_class", "default"):
                dst.attrs[k] = v
        for name in LAYOUT:
            if name not in ADDED_IN_MINOR:
                dst.create_dataset(name, data=src[name][()], maxshape=(None, *src[name].shape[1:]))
    exp = open_experiment(old)
    try:
        assert exp.n_volumes == 5
        np.testing.assert_allclose(exp["force/tip_magnitude"], np.linalg.norm(tip, axis=1))
        np.testing.assert_allclose(exp["force/time_s"], (t - t0) / 1e9)
        assert len(exp["force/ft_sequence"]) == 50
    finally:
        exp.close()

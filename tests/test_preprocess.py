"""The paper's preprocessing: cubic depth downsampling against scipy, depth maps of rendered
surfaces, pseudo volumes, min-max normalisation and sequence windows."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from inference.preprocess import (
    depth_map,
    depth_matrix,
    downsample_depth,
    downsample_depth_torch,
    model_frame,
    normalize_minmax,
    pseudo_volume,
    windows,
)
from mocks.oct import Renderer, Surface


def zoom_ref(v: np.ndarray, depth: int = 32) -> np.ndarray:
    return ndimage.zoom(v, (1,) * (v.ndim - 1) + (depth / v.shape[-1],), order=3)


@pytest.fixture(scope="module")
def renderer():
    return Renderer(seed=5)


def synthetic(renderer, i: int = 0, material: str = "phantom") -> tuple[np.ndarray, Surface]:
    s = Surface(
        indentation_mm=0.3 + 0.1 * i,
        tip_x_mm=0.2 * i - 0.4,
        tip_y_mm=-0.3,
        material=material,
        surface_depth_mm=0.9 + 0.05 * i,
        tilt_deg=(3.0, -2.0),
    )
    return renderer.render(s), s


def test_downsample_equals_scipy_zoom_on_random_volumes():
    v = np.random.default_rng(0).random((32, 32, 430)) * 1000.0
    ref = zoom_ref(v)
    ours = downsample_depth(v)
    assert ours.shape == (32, 32, 32) and ours.dtype == np.float32
    assert np.max(np.abs(ours - ref)) <= 1e-5 * np.ptp(v)


def test_downsample_equals_scipy_zoom_on_random_uint16_including_its_clipping():
    v = np.random.default_rng(3).integers(0, 65536, size=(32, 32, 430), dtype=np.uint16)
    ref = zoom_ref(v).astype(np.float64)  # random data overshoots: zoom clips into uint16
    assert np.max(np.abs(downsample_depth(v) - ref)) <= 1e-3 * 65535


@pytest.mark.parametrize("material", ["phantom", "tissue"])
def test_downsample_equals_scipy_zoom_on_synthetic_uint16_volumes(renderer, material):
    for i in range(3):
        v, _ = synthetic(renderer, i, material)
        ref = zoom_ref(v)  # the definition: zoom of the uint16 volume itself (rounded to uint16)
        assert ref.dtype == np.uint16
        assert np.max(np.abs(downsample_depth(v) - ref.astype(np.float64))) <= 1e-3 * np.ptp(v)


def test_downsample_equals_scipy_for_other_sizes():
    rng = np.random.default_rng(1)
    for n, depth in ((100, 32), (430, 64), (64, 17)):
        v = rng.random((3, 4, n))
        assert np.max(np.abs(downsample_depth(v, depth) - zoom_ref(v, depth))) < 1e-5


def test_batch_forms_match_the_per_volume_result_in_numpy_and_torch(renderer):
    batch = np.stack([synthetic(renderer, i)[0] for i in range(4)])
    single = np.stack([downsample_depth(v) for v in batch])
    np.testing.assert_allclose(downsample_depth(batch), single, rtol=0, atol=1e-2)
    t = downsample_depth_torch(batch)
    assert t.dtype == torch.float32 and tuple(t.shape) == (4, 32, 32, 32)
    np.testing.assert_allclose(t.numpy(), single, rtol=1e-5, atol=0.5)
    t32 = downsample_depth_torch(torch.from_numpy(batch.astype(np.int32)))
    np.testing.assert_allclose(t32.numpy(), downsample_depth(batch.astype(np.int32)), atol=0.5)
    tf = downsample_depth(torch.from_numpy(batch.astype(np.float32)))
    np.testing.assert_allclose(tf.numpy(), downsample_depth(batch.astype(np.float32)), atol=0.5)


def test_depth_matrix_is_built_once_per_size():
    assert depth_matrix(430, 32) is depth_matrix(430, 32)
    assert depth_matrix(430, 32).shape == (430, 32)
    with pytest.raises(ValueError):
        depth_matrix(430, 32).__setitem__((0, 0), 1.0)


def test_depth_map_finds_the_rendered_surface_within_one_sample(renderer):
    for material in ("phantom", "tissue"):
        for i in range(4):
            v, s = synthetic(renderer, i, material)
            zs, _ = renderer.surface_samples(s)
            d = depth_map(v)
            assert d.shape == (32, 32) and d.dtype == np.float32
            assert np.max(np.abs(d * 429 - zs)) <= 1.0


def test_depth_map_scaling_is_index_over_n_minus_one():
    v = np.zeros((2, 1, 5))
    v[0, 0, 0] = 1
    v[1, 0, 4] = 1
    np.testing.assert_array_equal(depth_map(v)[:, 0], [0.0, 1.0])


def test_pseudo_volume_has_exactly_one_voxel_per_a_scan_at_the_depth_maps_depth(renderer):
    v, _ = synthetic(renderer, 2)
    d = depth_map(v)
    p = pseudo_volume(d)
    assert p.shape == (32, 32, 32) and p.dtype == np.float32
    assert set(np.unique(p)) == {0.0, 1.0}
    np.testing.assert_array_equal(p.sum(axis=-1), np.ones((32, 32)))
    np.testing.assert_array_equal(p.argmax(-1), np.rint(d * 31).astype(int))
    batch = pseudo_volume(np.stack([d, d]))
    assert batch.shape == (2, 32, 32, 32) and batch.sum() == 2 * 32 * 32


def test_pseudo_volume_refuses_a_depth_map_outside_0_1():
    with pytest.raises(ValueError, match="must be in"):
        pseudo_volume(np.array([[1.5]]))


def test_minmax_normalises_each_volume_separately():
    rng = np.random.default_rng(2)
    batch = np.stack(
        [rng.random((4, 4, 4)) * 10 + k * 100 for k in range(3)] + [np.full((4, 4, 4), 7.0)]
    )
    out = normalize_minmax(batch)
    for k in range(3):
        assert out[k].min() == 0.0 and out[k].max() == pytest.approx(1.0)
    np.testing.assert_array_equal(out[3], 0.0)
    tout = normalize_minmax(torch.from_numpy(batch))
    np.testing.assert_allclose(tout.numpy(), out, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(0, 30), min_size=1, max_size=5),
    history=st.integers(1, 8),
    horizon=st.integers(0, 6),
)
def test_windows_never_cross_an_experiment(lengths, history, horizon):
    w = windows(lengths, history, horizon)
    starts = np.cumsum([0] + lengths)
    assert len(w.targets) == sum(max(0, n - history - horizon + 1) for n in lengths)
    for inp, tgt, e in zip(w.inputs, w.targets, w.experiment, strict=True):
        lo, hi = starts[e], starts[e + 1]
        assert lo <= inp[0] and tgt < hi
        np.testing.assert_array_equal(np.diff(inp), 1)
        assert tgt == inp[-1] + horizon


def test_windows_of_one_experiment_start_at_history_minus_one():
    w = windows(10, history=6, horizon=2)
    assert w.inputs[0].tolist() == [0, 1, 2, 3, 4, 5] and w.targets.tolist() == [7, 8, 9]
    with pytest.raises(ValueError, match="history = 0"):
        windows(10, 0)


@pytest.mark.parametrize(
    "representation", ["volume", "pseudo", "depth", "volume1", "pseudo1", "depth1"]
)
def test_a_batch_gives_the_same_frames_bit_for_bit_as_each_volume_alone(renderer, representation):
    """model_frame maps every volume of a batch (the dataset's chunks) exactly as it maps that
    volume alone (the streaming estimator's push)."""
    batch = np.stack([synthetic(renderer, i)[0] for i in range(3)])
    frames = model_frame(batch, representation)
    assert frames.dtype == np.float32
    for k in range(len(batch)):
        np.testing.assert_array_equal(frames[k], model_frame(batch[k], representation))
    base = representation.removesuffix("1")
    want = {"volume": (32, 32, 32), "pseudo": (32, 32, 32), "depth": (32, 32)}[base]
    assert frames.shape == (3, *want)


def test_model_frame_is_the_papers_preprocessing_for_each_representation(renderer):
    v, _ = synthetic(renderer, 1)
    np.testing.assert_array_equal(model_frame(v, "volume"), normalize_minmax(downsample_depth(v)))
    np.testing.assert_array_equal(model_frame(v, "depth"), depth_map(v))
    np.testing.assert_array_equal(model_frame(v, "pseudo"), pseudo_volume(depth_map(v)))
    np.testing.assert_array_equal(model_frame(v, "volume1"), model_frame(v, "volume"))
    with pytest.raises(ValueError, match="'volume2' is not one of"):
        model_frame(v, "volume2")


@pytest.mark.parametrize("representation", ["volume", "pseudo1", "depth"])
def test_the_datasets_frames_and_the_estimators_frames_of_a_recorded_file_are_identical(
    tmp_path, representation
):
    """The same raw volumes, read from an experiment file: the dataset (through the recorder's
    reader, preprocessed in chunks, cached) and the streaming estimator (one push at a time)
    hold bit-identical frames."""
    from inference import models
    from inference.data import ForceDataset
    from inference.runtime import StreamingEstimator
    from recorder.reader import open_experiment
    from tests._model_data import write_experiment

    path = write_experiment(tmp_path / "exp-000.h5", n=9, seed=1)
    single = representation.endswith("1")
    p = 1 if single else 4
    ds = ForceDataset([path], representation, p=p, cache_dir=tmp_path / "cache")
    name = {"volume": "resnet4d", "pseudo1": "resnet3d-s", "depth": "resnet3d-st"}[representation]
    est = StreamingEstimator(models.build(name, history=p), history=p,
                             representation=representation, bf16=False)  # fmt: skip
    with open_experiment(path) as f:
        raw = [f.volume(i) for i in range(f.n_volumes)]
    assert len(ds) == len(raw) - p + 1
    for i, r in enumerate(raw):
        est.push(r, i, 0)
        if i + 1 < p:
            continue
        x, _ = ds[i + 1 - p]
        got = est.window().numpy()
        np.testing.assert_array_equal(got[0] if single else got, x.numpy())
    # from the cache as well, on a second read
    again = ForceDataset([path], representation, p=p, cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(again.experiments[0].frames, ds.experiments[0].frames)

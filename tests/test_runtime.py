"""The streaming estimator (inference.runtime) computes what the plain model computes.

Models are random-init with randomised batch-norm statistics (so folding BN is not a no-op);
frames are raw uint16 volumes, preprocessed exactly as the training datasets do.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from inference import models
from inference import preprocess as pp
from inference.runtime import StreamingEstimator, flops_per_estimate, resolve_bf16
from mocks.oct.render import Surface, render

SHAPE = (32, 32, 430)


def _randomise_bn(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            n = m.num_features
            m.running_mean.copy_((torch.rand(n, generator=g) - 0.5) * 0.2)
            m.running_var.copy_(0.5 + 1.5 * torch.rand(n, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.data.copy_((torch.rand(n, generator=g) - 0.5) * 0.2)
    return model.eval()


def _model(name: str, history: int = 6, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return _randomise_bn(models.build(name, history=history), seed)


def _raw(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 65535, SHAPE, dtype=np.uint16) for _ in range(n)]


def _dataset_frame(raw: np.ndarray, representation: str) -> np.ndarray:
    """The training datasets' preprocessing (inference.data), numpy path."""
    base = representation.removesuffix("1")
    if base == "volume":
        return pp.normalize_minmax(pp.downsample_depth(raw))
    d = pp.depth_map(raw)
    return d if base == "depth" else pp.pseudo_volume(d)


def _plain_forward(model, frames: list[np.ndarray]) -> float:
    x = torch.from_numpy(np.stack(frames)).float()
    with torch.inference_mode():
        return float(model.eval()(x[None] if x.dim() > 1 else x)[0])


# one ResNet4D (stem taps cached), recurrent models (per-frame CNN / input convs cached), spatial
# and spatio-temporal models on depth maps (plain forward of the window), a single-frame model
STREAMED = [
    ("resnet4d", "stem-taps"),
    ("facresnet4d", "frames"),
    ("resnet3d-gru", "frames"),
    ("cgru-resnet3d", "frames"),
    ("clstm-resnet2d", "frames"),
    ("resnet3d-st", "window"),
    ("resnet3d-s", "single"),
]


@pytest.mark.parametrize("name,mode", STREAMED)
def test_streaming_fp32_equals_plain_forward_of_each_window(name, mode):
    model = _model(name)
    est = StreamingEstimator(model, bf16=False)
    assert est.mode == mode
    raw = _raw(8 if name != "cgru-resnet3d" else 7)
    rep = models.INPUTS[name]
    frames = [_dataset_frame(r, rep) for r in raw]
    p = est.history
    checked = 0
    for i, r in enumerate(raw):
        est.push(r, frame_index=i, t_ns=i * 16_666_667)
        assert est.ready() == (i + 1 >= p)
        if not est.ready():
            continue
        window = frames[i + 1 - p : i + 1]
        want = _plain_forward(model, window[-1] if p == 1 else window)
        got = est.estimate()
        assert got == pytest.approx(want, rel=1e-5, abs=1e-7 * max(1.0, abs(want)))
        checked += 1
    assert checked == len(raw) - p + 1


def _sine_session(n: int, seed: int = 3) -> tuple[list[np.ndarray], np.ndarray]:
    """Rendered volumes of a sine indentation (0 .. 0.4 mm) and a force label proportional to it."""
    t = np.arange(n) / 60.0
    depth = 0.2 * (1 - np.cos(2 * np.pi * 1.5 * t))
    vols = [render(Surface(indentation_mm=float(d)), seed=seed) for d in depth]
    return vols, (depth * 2.5).astype(np.float32)  # 2.5 N/mm, a phantom-like stiffness


def _train_briefly(name: str, vols, labels, steps: int, batch: int) -> torch.nn.Module:
    """A few Adam steps on the rendered session: features that follow the force (random-init
    outputs barely vary with the input, so bf16 rounding would be judged against no signal)."""
    torch.manual_seed(0)
    model = models.build(name)
    p = model.history
    frames = torch.from_numpy(np.stack([_dataset_frame(v, "volume") for v in vols]))
    y = torch.from_numpy(labels)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    model.train()
    for _ in range(steps):
        idx = torch.randint(p - 1, len(vols), (batch,), generator=g)
        x = torch.stack([frames[i - p + 1 : i + 1] for i in idx]) if p > 1 else frames[idx]
        loss = torch.nn.functional.mse_loss(model(x), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def test_bf16_estimates_of_a_trained_resnet4d_stay_within_one_percent_of_the_label_std():
    vols, labels = _sine_session(48)
    model = _train_briefly("resnet4d", vols, labels, steps=30, batch=4)
    fp32 = StreamingEstimator(model, bf16=False)
    bf16 = StreamingEstimator(model, bf16=True)
    assert bf16.bf16 and not fp32.bf16
    a, b = [], []
    for i, v in enumerate(vols):
        fp32.push(v, i, 0)
        bf16.push(v, i, 0)
        if fp32.ready():
            a.append(fp32.estimate())
            b.append(bf16.estimate())
    a, b = np.array(a), np.array(b)
    assert np.corrcoef(a, labels[5:])[0, 1] > 0.8  # the model really follows the force
    err = np.max(np.abs(b - a))
    assert err <= 0.01 * np.std(labels), (err, np.std(labels))


def test_reset_and_a_restarted_frame_index_start_a_fresh_window():
    model = _model("resnet4d")
    est = StreamingEstimator(model, bf16=False)
    a, b = _raw(6, seed=1), _raw(6, seed=2)
    for i, r in enumerate(a):
        est.push(r, i, 0)
    assert est.ready()
    est.reset()
    for i, r in enumerate(b[:5]):
        est.push(r, 100 + i, 0)
        assert not est.ready()  # no frame of experiment a fills the window
    est.push(b[5], 105, 0)
    want = _plain_forward(model, [_dataset_frame(r, "volume") for r in b])
    assert est.estimate() == pytest.approx(want, rel=1e-5)
    # a frame index that does not grow (a new experiment) resets by itself
    est.push(a[0], 0, 0)
    assert est.restarts == 1 and not est.ready()


@pytest.mark.parametrize("name", ["resnet4d", "cgru-resnet2d"])
def test_frames_pushed_between_estimates_are_encoded_once_at_the_next_estimate(name):
    """The service pushes every volume it drained, then estimates once: the frames pushed since
    the last estimate are encoded together; frames that left the window are never encoded."""
    model = _model(name)
    est = StreamingEstimator(model, bf16=False)
    raw = _raw(20, seed=4)
    frames = [_dataset_frame(r, models.INPUTS[name]) for r in raw]
    plan = [(6, 6), (3, 3), (1, 1), (10, 6)]  # (volumes pushed, frames encoded at the estimate)
    i = 0
    for pushed, encoded in plan:
        for _ in range(pushed):
            est.push(raw[i], i, 0)
            i += 1
        got = est.estimate()
        assert est.encoded_last == encoded
        assert got == pytest.approx(_plain_forward(model, frames[i - 6 : i]), rel=1e-5)


def test_missing_frame_indices_are_counted_as_gaps():
    est = StreamingEstimator(_model("resnet3d-s"), bf16=False)
    for i in (0, 1, 4, 5, 9):
        est.push(_raw(1, seed=i)[0], i, 0)
    assert est.gaps == 2 + 3
    assert est.restarts == 0


@pytest.mark.parametrize(
    "name,pseudo,p,f", [("cgru-resnet2d", False, 4, 2), ("resnet4d", True, 6, 1)]
)
def test_checkpoint_round_trip_through_from_checkpoint(tmp_path, name, pseudo, p, f):
    from inference.data import Preprocessing, representation_for
    from inference.train import TrainConfig, build_checkpoint

    model = _model(name, history=p)
    cfg = TrainConfig(data=["x"], model=name, out=str(tmp_path / "m.pt"), p=p, f=f, pseudo=pseudo)
    rep = representation_for(models.INPUTS[name], pseudo)
    ckpt = build_checkpoint(cfg, model.state_dict(), rep, Preprocessing(), ["a"], [], {})
    torch.save(ckpt, cfg.out)

    est = StreamingEstimator.from_checkpoint(cfg.out, "cpu", bf16=False)
    assert (est.model_name, est.history, est.horizon, est.representation) == (name, p, f, rep)
    raw = _raw(p + 1, seed=5)
    for i, r in enumerate(raw):
        est.push(r, i, 0)
    want = _plain_forward(model, [_dataset_frame(r, rep) for r in raw[1:]])
    assert est.estimate() == pytest.approx(want, rel=1e-5)


def test_resnet4d_per_frame_reuse_halves_the_work_per_estimate():
    est = StreamingEstimator(_model("resnet4d"), bf16=False)
    for i, r in enumerate(_raw(6)):
        est.push(r, i, 0)
    fl = flops_per_estimate(est)
    assert 0.9e9 < fl["window_forward"] < 1.3e9  # "about 1 GFLOP per estimate"
    # the stem (5 taps of 5x5x5 over 6 frames) is about 45 % of the window; an estimate runs none
    # of it, each push one frame's share
    assert fl["estimate"] < 0.6 * fl["window_forward"]
    assert fl["push"] == pytest.approx((fl["window_forward"] - fl["estimate"]) / 6, rel=1e-6)


def test_bf16_auto_follows_the_device_and_rejects_unknown_values():
    assert resolve_bf16(False, torch.device("cpu")) is False
    assert resolve_bf16(True, torch.device("cpu")) is True
    with pytest.raises(ValueError, match="bf16 = 'yes'"):
        resolve_bf16("yes", torch.device("cpu"))


def test_unfused_stem_taps_use_the_models_own_stem_faces_and_equal_the_plain_forward():
    """fuse=False keeps the model's own Conv4dBN stem: its fold/combine and the model's trunk."""
    model = _model("resnet4d")
    est = StreamingEstimator(model, bf16=False, fuse=False)
    assert est.mode == "stem-taps" and est.net is est.model
    raw = _raw(7, seed=6)
    frames = [_dataset_frame(r, "volume") for r in raw]
    for i, r in enumerate(raw):
        est.push(r, i, 0)
        if est.ready():
            want = _plain_forward(model, frames[i - 5 : i + 1])
            assert est.estimate() == pytest.approx(want, rel=1e-5)


def test_the_inference_copy_patches_no_methods_and_leaves_the_model_untouched():
    from inference.fusion import LowpConv, inference_copy
    from inference.models.recurrent import RecurrentLayer

    model = _model("cgru-resnet3d")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fused = inference_copy(model)
    layers = [m for m in fused.modules() if isinstance(m, RecurrentLayer)]
    assert layers and all(not {"recur", "step", "forward"} & set(vars(m)) for m in layers)
    assert isinstance(layers[0].h_gates, LowpConv)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k


@pytest.mark.parametrize("name", ["resnet4d", "facresnet4d", "resnet3d-gru"])
def test_fused_residual_blocks_in_channels_last_fp32_equal_the_plain_forward(name):
    """The fused 4D residual blocks (pool shortcut added in place, channels-last stem taps) are
    the model's arithmetic: in fp32 with the channels-last layouts of the bf16 path they give
    the plain forward of every window."""
    from inference.fusion import FusedResBlock4d

    model = _model(name)
    est = StreamingEstimator(model, bf16=False, channels_last=True)
    assert est.channels_last and any(isinstance(m, FusedResBlock4d) for m in est.net.modules())
    raw = _raw(8, seed=7)
    frames = [_dataset_frame(r, "volume") for r in raw]
    for i, r in enumerate(raw):
        est.push(r, i, 0)
        if est.ready():
            want = _plain_forward(model, frames[i - 5 : i + 1])
            assert est.estimate() == pytest.approx(want, rel=1e-5, abs=1e-7)


def test_the_earlier_inference_copy_is_still_selectable_and_agrees_in_bf16():
    """blocks=False (the before of the benchmarks) keeps the model-form blocks; both bf16 paths
    stay within bf16 rounding of the fp32 reference and of each other."""
    from inference.fusion import FusedResBlock4d

    model = _model("resnet4d")
    new = StreamingEstimator(model, bf16=True)
    old = StreamingEstimator(model, bf16=True, blocks=False)
    assert not any(isinstance(m, FusedResBlock4d) for m in old.net.modules())
    assert new.describe()["blocks"] and not old.describe()["blocks"]
    for i, r in enumerate(_raw(7, seed=8)):
        new.push(r, i, 0)
        old.push(r, i, 0)
        if new.ready():
            a, b, ref = new.estimate(), old.estimate(), new.reference()
            scale = max(abs(ref), 1e-3)
            assert abs(a - ref) <= 0.05 * scale and abs(a - b) <= 0.05 * scale, (a, b, ref)


def test_pool2_equals_avg_pool3d_in_any_layout():
    from inference.fusion import pool2

    x = torch.randn(6, 16, 9, 8, 8)
    want = torch.nn.functional.avg_pool3d(x, 2, 2)
    for t in (x, x.contiguous(memory_format=torch.channels_last_3d)):
        got = pool2(t)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_the_frozen_per_estimate_network_computes_what_the_eager_one_does():
    """freeze="auto" traces and freezes ResNet4D's per-estimate network (TorchScript) at the
    first estimate: the same operations, so the same estimates, fp32 and bf16; other models
    keep the eager path."""
    model = _model("resnet4d")
    for bf16 in (False, True):
        a = StreamingEstimator(model, bf16=bf16)
        b = StreamingEstimator(model, bf16=bf16, freeze=False)
        assert a.freeze and not b.freeze and a.describe()["frozen"]
        for i, r in enumerate(_raw(8, seed=9)):
            a.push(r, i, 0)
            b.push(r, i, 0)
            if a.ready():
                assert a.estimate() == pytest.approx(b.estimate(), rel=1e-6, abs=1e-9)
    assert not StreamingEstimator(_model("cgru-resnet2d"), bf16=False).freeze

"""Stateful models (cgru-resnet3d-stream, cgru-resnet2d-stream): the stream computes what the
window form computes, carries and resets its state, trains by truncated back-propagation
through time and is evaluated and estimated live the way it runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from inference import models
from inference.data import Experiment, ForceDataset
from inference.evaluate import evaluate
from inference.runtime import StreamingEstimator, flops_per_estimate
from inference.sequences import Lanes, predict_stream, stream_experiment
from inference.train import TrainConfig, load_model, train
from tests._model_data import write_experiments
from tests.test_runtime import _dataset_frame, _model, _raw

STREAM = ["cgru-resnet2d-stream", "cgru-resnet3d-stream"]


def test_the_stream_models_are_in_the_registry_as_stateful_convgru_resnets():
    for name in STREAM:
        info = models.info(name)
        assert info.stateful and info.family == "ConvGRUStream" and info.temporal
        assert models.build(name).stateful
    assert not any(models.build(n).stateful for n in models.NAMES if n not in STREAM)


@pytest.mark.parametrize("name", STREAM)
def test_the_stream_run_in_pieces_equals_one_run_and_the_window_form_from_zero(name):
    model = _model(name, history=4, seed=1)
    x = torch.rand(2, *models.input_shape(name, 7, size=16))
    with torch.no_grad():
        whole, _ = model.forward_sequence(x)
        first, state = model.forward_sequence(x[:, :3])
        rest, _ = model.forward_sequence(x[:, 3:], state)
        window = model(x)
    torch.testing.assert_close(torch.cat([first, rest], 1), whole, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(window, whole[:, -1], rtol=1e-5, atol=1e-7)
    assert not torch.allclose(rest, model.forward_sequence(x[:, 3:])[0])  # the state matters


def test_a_lane_that_is_not_kept_starts_again_from_the_zero_state():
    model = _model("cgru-resnet2d-stream", seed=2)
    x = torch.rand(2, 5, 16, 16)
    with torch.no_grad():
        _, state = model.forward_sequence(torch.rand(2, 4, 16, 16))
        carried, _ = model.forward_sequence(x, state, torch.tensor([False, True]))
        fresh, _ = model.forward_sequence(x)
        kept, _ = model.forward_sequence(x, state)
    torch.testing.assert_close(carried[0], fresh[0])
    torch.testing.assert_close(carried[1], kept[1])


def _experiment(name: str, n: int, first: int = 0, invalid=()) -> Experiment:
    """Frame i holds the number first + i, and its label is that number / 100."""
    valid = np.ones(n, bool)
    valid[list(invalid)] = False
    values = np.arange(first, first + n, dtype=np.float32)
    return Experiment(name, None, values[:, None].repeat(2, 1), values / 100, valid)


def test_lanes_walk_experiments_in_order_carry_on_restart_and_mask_the_warm_up():
    exps = [_experiment("a", 30, invalid=[12]), _experiment("b", 25, first=1000)]
    lanes = Lanes(exps, batch=3, length=5, warmup=4, horizon=1, lifetime=10, seed=0)
    seen = [lanes.next_batch() for _ in range(6)]
    for b in range(3):
        for step, (x, y, mask, keep) in enumerate(seen):
            frames, ok = x[b, :, 0].numpy(), mask[b].numpy()
            assert np.all(np.diff(frames) == 1)  # consecutive frames of one experiment
            if not keep[b]:
                start, age = frames[0], 0
            else:
                assert step > 0 and frames[0] == start + age  # on where the lane stopped
            assert not ok[age + np.arange(5) < 3].any()  # no loss on warmup - 1 frames
            assert np.allclose(y[b].numpy()[ok], (frames[ok] + 1) / 100)  # frame i + f's label
            assert not ok[frames + 1 == 12].any()  # nor on an invalid label
            age += 5
            assert age <= 10  # the lifetime restarts it
        # restarts at steps 0, 2 and 4 at least (and where an experiment ran out)
        assert sum(not k[b] for _, _, _, k in seen) >= 3


def test_lanes_refuse_experiments_shorter_than_one_segment():
    with pytest.raises(ValueError, match="no experiment holds 16 frames"):
        Lanes([_experiment("a", 10)], batch=2, length=16, warmup=4)


def test_predict_stream_scores_the_frames_a_windowed_model_of_the_same_p_is_scored_on(tmp_path):
    write_experiments(tmp_path, count=2, n=20)
    ds = ForceDataset(sorted(tmp_path.glob("exp-*.h5")), "depth", p=4, f=0)
    model = _model("cgru-resnet2d-stream", history=4)
    y, yhat, keys = predict_stream(model, ds)
    assert keys == [ds.key(i) for i in range(len(ds))]
    assert np.allclose(y, ds.targets())
    exp = ds.experiments[0]
    full = stream_experiment(model, exp.frames)
    with torch.no_grad():
        direct, _ = model.forward_sequence(torch.from_numpy(exp.frames)[None])
    assert np.allclose(full, direct[0].numpy(), atol=1e-6)  # chunked as one


# bf16 on the 2D model: a CPU without AMX emulates bf16, minutes for the 3D one
@pytest.mark.parametrize("name, bf16, atol", [("cgru-resnet3d-stream", False, 2e-5),
                                              ("cgru-resnet2d-stream", True, 2e-2)])  # fmt: skip
def test_the_streaming_estimator_steps_once_per_frame_and_matches_the_stream(name, bf16, atol):
    model = _model(name, history=3, seed=4)
    rep = models.info(name).input_kind
    est = StreamingEstimator(model, history=3, bf16=bf16, representation=rep)
    assert est.mode == "state"
    raws = _raw(8, seed=4)
    frames = torch.from_numpy(np.stack([_dataset_frame(r, rep) for r in raws]))
    with torch.no_grad():
        stream, _ = model.forward_sequence(frames[None])
    got = []
    for i, raw in enumerate(raws):
        est.push(raw, i)
        if i == 1:
            assert not est.ready()  # the warm-up is history frames
        if i in (2, 3, 6, 7):  # estimates skipped at 4, 5: those frames are still stepped
            got.append((i, est.estimate()))
    assert est.encoded_total == 8
    scale = float(stream.abs().max())
    for i, force in got:
        assert abs(force - float(stream[0, i])) <= atol * max(scale, 1e-3), (i, force)
    flops = flops_per_estimate(est)
    # a frame's step: one of the window's state steps (it has history - 1: its first step is
    # from zero) and one input convolution
    assert flops["window_forward"] / 3 < flops["push"] < flops["window_forward"] / 2
    if name == "cgru-resnet3d-stream":  # at 32^3 the trunk on the state is far less
        assert 0 < flops["estimate"] < flops["push"] / 10


def test_frames_pushed_without_estimates_are_stepped_in_bounded_batches():
    from inference.runtime import MAX_UNSTEPPED

    model = _model("cgru-resnet2d-stream", history=2, seed=6)
    est = StreamingEstimator(model, history=2, representation="depth", bf16=False)
    raws = _raw(MAX_UNSTEPPED + 5, seed=6)
    for i, raw in enumerate(raws):
        est.push(raw, i)
        assert len(est._unstepped) < MAX_UNSTEPPED
    frames = torch.from_numpy(np.stack([_dataset_frame(r, "depth") for r in raws]))
    with torch.no_grad():
        stream, _ = model.forward_sequence(frames[None])
    assert est.estimate() == pytest.approx(float(stream[0, -1]), rel=1e-4, abs=1e-6)


def test_the_estimator_state_resets_after_a_gap_longer_than_max_gap_and_on_reset():
    model = _model("cgru-resnet2d-stream", history=2, seed=5)
    est = StreamingEstimator(model, history=2, representation="depth", bf16=False, max_gap=3)
    raws = _raw(12, seed=5)
    for i in range(4):
        est.push(raws[i], i)
    est.estimate()
    est.push(raws[4], 7)  # 3 missing: the state carries on
    assert est.state_resets == 0 and est.ready()
    est.push(raws[5], 12)  # 4 missing: reset, warm-up again
    assert est.state_resets == 1 and not est.ready()
    est.push(raws[6], 13)
    fresh = StreamingEstimator(model, history=2, representation="depth", bf16=False)
    fresh.push(raws[5], 0)
    fresh.push(raws[6], 1)
    assert est.estimate() == pytest.approx(fresh.estimate(), abs=1e-7)
    est.reset()
    assert not est.ready()


def test_rig_train_trains_a_stream_model_by_tbptt_and_evaluate_streams_it(tmp_path):
    data = tmp_path / "data"
    write_experiments(data, count=3, n=60)
    out = tmp_path / "stream.pt"
    cfg = TrainConfig(data=[str(data)], model="cgru-resnet2d-stream", out=str(out), p=4,
                      max_steps=30, epochs=100, batch=2, tbptt=8, lane_frames=24, lr=3e-3,
                      val=["exp-002"], progress=False)  # fmt: skip
    result = train(cfg)
    assert result["steps"] == 30 and np.isfinite(result["val_mae"])
    first, last = np.mean(result["losses"][:5]), np.mean(result["losses"][-5:])
    assert last < first, (first, last)
    model, ckpt = load_model(out)
    assert model.stateful and ckpt["p"] == 4 and ckpt["config"]["tbptt"] == 8
    report = evaluate(str(out), [str(data / "exp-002.h5")])
    held = ForceDataset([data / "exp-002.h5"], "depth", p=4)
    assert report["models"][0]["n"] == len(held)
    # the checkpoint's validation MAE is the streamed one, the same as evaluate's
    assert report["models"][0]["mae_mN"] == pytest.approx(ckpt["metrics"]["val_mae"] * 1e3,
                                                          rel=1e-4)  # fmt: skip

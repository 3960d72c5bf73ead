"""Training: EMA arithmetic, checkpoint contents and round trip, determinism and resume (on the
small synthetic files of tests/_model_data.py), and that a short run on a recorded mock session
learns (lower training loss, beats the constant predictor on a held-out experiment;
tests/conftest.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from inference.checkpoint import load_checkpoint, load_state
from inference.data import ForceDataset, Preprocessing, cache_path, kfold, load_experiment
from inference.train import EMA, TrainConfig, load_model, predict, state_path, train
from recorder import open_experiment
from tests._model_data import write_experiment, write_experiments

MODEL = "resnet2d-s"  # the cheapest model: single depth maps


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("experiments")
    write_experiments(folder, count=3, n=40)
    return folder


def config(data_dir, out, **kw) -> TrainConfig:
    base = dict(data=[str(data_dir)], model=MODEL, out=str(out), p=1, epochs=100, batch=8,
                lr=1e-3, seed=3, val=["exp-002"], progress=False)  # fmt: skip
    return TrainConfig(**{**base, **kw})


def test_ema_follows_tf_decay_schedule():
    model = nn.Linear(1, 1, bias=False)
    ema = EMA(model, decay=0.999)
    shadow = 0.0
    with torch.no_grad():
        model.weight.fill_(0.0)
    ema = EMA(model, decay=0.999)
    for n, w in enumerate([1.0, 2.0, 4.0, -3.0]):
        with torch.no_grad():
            model.weight.fill_(w)
        d = min(0.999, (1 + n) / (10 + n))
        shadow = d * shadow + (1 - d) * w
        ema.update(model)
        assert ema.shadow["weight"].item() == pytest.approx(shadow, rel=1e-6)
    assert ema.updates == 4
    ema.updates = 10_000
    assert ema.rate() == 0.999


def test_checkpoint_round_trip_rebuilds_the_estimator(data_dir, tmp_path):
    out = tmp_path / "ckpt.pt"
    result = train(config(data_dir, out, max_steps=3))
    assert result["steps"] == 3
    model, ckpt = load_model(out)
    assert ckpt["model"] == MODEL and ckpt["p"] == 1 and ckpt["f"] == 0
    assert ckpt["representation"] == "depth1"
    assert ckpt["train_experiments"] == ["exp-000", "exp-001"]
    assert ckpt["val_experiments"] == ["exp-002"]
    assert ckpt["preprocessing"] == Preprocessing().to_dict()
    assert ckpt["metrics"]["step"] == 3 and "val_mae" in ckpt["metrics"]
    ds = ForceDataset([data_dir / "exp-002.h5"], ckpt["representation"], ckpt["p"], ckpt["f"],
                      Preprocessing(**ckpt["preprocessing"]))  # fmt: skip
    y, yhat = predict(model, ds)
    assert float(np.mean(np.abs(yhat - y))) == pytest.approx(ckpt["metrics"]["val_mae"], rel=1e-5)
    for k, v in ckpt["state_dict"].items():  # the saved weights are the EMA, not the raw ones
        torch.testing.assert_close(model.state_dict()[k], v)
    raw = load_state(state_path(out), model_name=MODEL)["model"]
    assert not torch.equal(raw["fc.weight"], ckpt["state_dict"]["fc.weight"])


def test_same_seed_gives_same_weights_and_resume_continues_exactly(data_dir, tmp_path):
    a = tmp_path / "a.pt"
    train(config(data_dir, a, max_steps=6, epochs=3))
    b = tmp_path / "b.pt"
    train(config(data_dir, b, max_steps=6, epochs=3))
    c = tmp_path / "c.pt"
    train(config(data_dir, c, max_steps=4, epochs=3))  # stops mid-epoch 1 (3 steps per epoch)
    train(config(data_dir, c, max_steps=6, epochs=3, resume=True))
    sa, sb, sc = (load_checkpoint(p)["state_dict"] for p in (a, b, c))
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0)
        torch.testing.assert_close(sa[k], sc[k], rtol=1e-6, atol=1e-8)
    assert load_state(state_path(c))["step"] == 6


def test_short_training_on_a_recorded_mock_session_learns_and_beats_constant_on_held_out(
    trained_checkpoint,
):
    """The conftest fixtures: a `rig session --mock` recording (3 x 6 s), resnet2d-s trained for
    600 steps on two experiments; the third (exp-001) is never trained on."""
    result, folder = trained_checkpoint["result"], trained_checkpoint["dir"]
    held_name = trained_checkpoint["held_out"]
    losses = result["losses"]
    assert len(losses) == trained_checkpoint["steps"]
    first, last = float(np.mean(losses[:10])), float(np.mean(losses[-20:]))
    assert last < 0.5 * first, (first, last)
    model, ckpt = load_model(trained_checkpoint["path"])
    assert ckpt["val_experiments"] == [held_name] and held_name not in ckpt["train_experiments"]
    train_files = [folder / f"{n}.h5" for n in ckpt["train_experiments"]]
    train_y = ForceDataset(train_files, "depth1", 1).targets()
    held = ForceDataset([folder / f"{held_name}.h5"], "depth1", 1)
    with open_experiment(folder / f"{held_name}.h5") as e:
        n_volumes = e.n_volumes  # ~360 in 6 s at 60 Hz; a loaded host's mock loses some
    # most held-out volumes have a valid label (wrench datagrams a starved receiver lost leave
    # gaps, whose labels are invalid), and 2 s of them at least to judge on
    assert len(held) >= 0.8 * n_volumes and len(held) > 120, (len(held), n_volumes)
    y, yhat = predict(model, held)
    constant = float(np.mean(np.abs(y - train_y.mean())))
    mae = float(np.mean(np.abs(yhat - y)))
    assert mae < 0.5 * constant, (mae, constant)
    assert ckpt["metrics"]["val_mae"] == pytest.approx(min(
        h["val_mae"] for h in ckpt["metrics"]["history"]), rel=1e-6)  # fmt: skip


def test_unknown_validation_experiment_is_named(data_dir, tmp_path):
    with pytest.raises(ValueError, match="exp-999"):
        train(config(data_dir, tmp_path / "x.pt", val=["exp-999"], max_steps=1))


def test_windows_stay_inside_experiments_and_skip_invalid_labels(tmp_path):
    a = write_experiment(tmp_path / "a.h5", n=12, seed=1, invalid=(7,))
    b = write_experiment(tmp_path / "b.h5", n=10, seed=2)
    ds = ForceDataset([a, b], "depth", p=4, f=2)
    keys = [ds.key(i) for i in range(len(ds))]
    # a: newest frames 3..9, labels 5..11 without 7; b: newest 3..7, labels 5..9
    assert keys == [("a", t) for t in (5, 6, 8, 9, 10, 11)] + [("b", t) for t in range(5, 10)]
    x, y = ds[0]
    assert x.shape == (4, 32, 32)
    exp = ds.experiments[0]
    torch.testing.assert_close(x, torch.from_numpy(exp.frames[0:4]))
    assert y.item() == exp.force[5]
    single = ForceDataset([a], "depth1", p=4, f=2)
    torch.testing.assert_close(single[0][0], torch.from_numpy(exp.frames[3]))


def test_preprocessing_is_cached_beside_the_file_and_redone_when_it_changes(tmp_path):
    path = write_experiment(tmp_path / "e.h5", n=6, seed=4)
    first = load_experiment(path, "volume")
    side = cache_path(path, "volume", Preprocessing())
    assert side.parent == tmp_path and side.name.startswith("e.cache-volume-") and side.exists()
    assert first.frames.shape == (6, 32, 32, 32) and first.frames.dtype == np.float32
    assert 0.0 == first.frames[0].min() and first.frames[0].max() == 1.0
    stamp = side.stat().st_mtime_ns
    again = load_experiment(path, "volume")
    assert side.stat().st_mtime_ns == stamp  # read from the cache, not recomputed
    np.testing.assert_array_equal(again.frames, first.frames)
    assert cache_path(path, "volume", Preprocessing(depth=16)) != side
    write_experiment(path, n=6, seed=5)  # the source changes: its identity and key change
    assert cache_path(path, "volume", Preprocessing()) != side


def test_kfold_splits_by_experiment_and_covers_each_once():
    names = [f"exp-{i:02d}" for i in range(20)]
    tests = []
    for fold in range(5):
        tr, te = kfold(names, 5, fold)
        assert not set(tr) & set(te) and len(tr) + len(te) == 20
        tests += te
    assert sorted(tests) == names
    with pytest.raises(ValueError, match="fold=5"):
        kfold(names, 5, 5)

"""`rig train`'s TensorBoard scalars, read back with TensorBoard's own EventAccumulator: the tags
are there, one loss per step, and the validation numbers are the checkpoint's; --no-tensorboard
and a missing tensorboard package (an explicit --logdir refused, the default one warned about)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from inference import train as train_mod
from inference.checkpoint import load_checkpoint, load_state
from inference.train import state_path
from rig.cli import main
from tests._model_data import write_experiments

MODEL = "resnet2d-s"  # the cheapest model: single depth maps
STEPS = 5  # 3 steps per epoch: validations at steps 3 and 5


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("experiments")
    write_experiments(folder, count=3, n=12)
    return folder


def rig_train(data_dir, out, *extra) -> int:
    return main(["train", "--data", str(data_dir), "--model", MODEL, "--p", "1", "--batch", "8",
                 "--epochs", "2", "--max-steps", str(STEPS), "--lr", "1e-3", "--val", "exp-002",
                 "--no-progress", "--out", str(out), *extra])  # fmt: skip


def scalars(logdir) -> dict[str, list]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})  # 0: keep every event
    acc.Reload()
    return {tag: acc.Scalars(tag) for tag in acc.Tags()["scalars"]}


def test_rig_train_writes_loss_lr_throughput_and_the_checkpoints_validation_metrics(
    data_dir, tmp_path, capsys
):
    out = tmp_path / "runs" / "ckpt.pt"
    assert rig_train(data_dir, out) == 0
    logdir = tmp_path / "runs" / "ckpt.tb"  # the default: beside --out
    assert f"tensorboard --logdir {logdir}" in capsys.readouterr().out
    tb = scalars(logdir)
    assert {"train/loss", "train/lr", "train/epoch_loss", "train/throughput", "val/mae",
            "val/rmae", "val/pcc", "val/mse"} <= set(tb)  # fmt: skip
    ckpt = load_checkpoint(out)
    history = ckpt["metrics"]["history"]
    # one loss and one learning rate per step, steps 1..STEPS
    assert [e.step for e in tb["train/loss"]] == list(range(1, STEPS + 1))
    assert all(e.value == pytest.approx(1e-3, rel=1e-6) for e in tb["train/lr"])
    losses = np.array([e.value for e in tb["train/loss"]])
    assert np.all(np.isfinite(losses)) and np.all(losses > 0)
    # per validation: the numbers the checkpoint's history holds (float32 in the event file)
    for tag, key in (("val/mae", "val_mae"), ("val/rmae", "val_rmae"), ("val/pcc", "val_pcc"),
                     ("val/mse", "val_mse")):  # fmt: skip
        assert [e.step for e in tb[tag]] == [h["step"] for h in history] == [3, STEPS]
        for event, h in zip(tb[tag], history, strict=True):
            assert event.value == pytest.approx(h[key], rel=1e-6, nan_ok=True), tag
    # the best checkpoint's MAE is one of the logged ones, and the final one the newest logged
    assert ckpt["metrics"]["val_mae"] in [pytest.approx(e.value, rel=1e-6) for e in tb["val/mae"]]
    epoch_losses = [h["train_loss"] for h in history]
    assert [e.value for e in tb["train/epoch_loss"]] == pytest.approx(epoch_losses, rel=1e-6)
    assert all(np.isfinite(e.value) and e.value > 0 for e in tb["train/throughput"])


def test_rig_train_logdir_puts_the_event_files_there_and_resume_appends(data_dir, tmp_path):
    out, logdir = tmp_path / "ckpt.pt", tmp_path / "tb" / "run1"
    assert rig_train(data_dir, out, "--logdir", str(logdir)) == 0
    assert not (tmp_path / "ckpt.tb").exists()
    first = scalars(logdir)
    assert len(first["train/loss"]) == STEPS
    # resuming to more steps continues the same curves at the next steps
    args = ["train", "--data", str(data_dir), "--model", MODEL, "--p", "1", "--epochs", "4",
            "--max-steps", str(STEPS + 3), "--lr", "1e-3", "--val", "exp-002", "--no-progress",
            "--out", str(out), "--logdir", str(logdir), "--resume"]  # fmt: skip
    assert main(args) == 0
    steps = [e.step for e in scalars(logdir)["train/loss"]]
    assert steps == list(range(1, STEPS + 4))


def test_no_tensorboard_writes_no_event_files(data_dir, tmp_path):
    out = tmp_path / "ckpt.pt"
    assert rig_train(data_dir, out, "--no-tensorboard") == 0
    assert out.exists() and not (tmp_path / "ckpt.tb").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.last.pt", "ckpt.pt"]


def test_logdir_with_no_tensorboard_is_a_usage_error(data_dir, tmp_path, capsys):
    rc = rig_train(data_dir, tmp_path / "c.pt", "--no-tensorboard", "--logdir", str(tmp_path))
    assert rc == 2
    assert "--no-tensorboard" in capsys.readouterr().err


@pytest.fixture
def no_tensorboard(monkeypatch):
    """The tensorboard package as if not installed: importing it raises ImportError."""
    for name in list(sys.modules):
        if name == "tensorboard" or name.startswith(("tensorboard.", "torch.utils.tensorboard")):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    monkeypatch.setattr(train_mod, "_tb_warned", False)


def test_missing_tensorboard_with_explicit_logdir_is_refused_naming_the_extra(
    data_dir, tmp_path, capsys, no_tensorboard
):
    out = tmp_path / "ckpt.pt"
    rc = rig_train(data_dir, out, "--logdir", str(tmp_path / "tb"))
    err = capsys.readouterr().err
    assert rc == 2
    assert "pip install 'octforce-rig[tensorboard]'" in err and str(tmp_path / "tb") in err
    assert not out.exists() and not (tmp_path / "tb").exists()  # refused before training


def test_missing_tensorboard_with_the_default_logdir_warns_once_and_trains(
    data_dir, tmp_path, capsys, no_tensorboard
):
    assert rig_train(data_dir, tmp_path / "a.pt") == 0
    assert rig_train(data_dir, tmp_path / "b.pt") == 0
    text = capsys.readouterr().out
    assert text.count("warning: no TensorBoard logs") == 1
    assert "pip install 'octforce-rig[tensorboard]'" in text
    assert (tmp_path / "a.pt").exists() and (tmp_path / "b.pt").exists()
    assert not (tmp_path / "a.tb").exists() and not (tmp_path / "b.tb").exists()


def test_under_torchrun_only_rank_0_writes_one_event_file(tmp_path):
    """Two gloo processes on 127.0.0.1: one event file, one loss per global step, and the
    validation MAE of the checkpoint rank 0 wrote."""
    data = tmp_path / "data"
    write_experiments(data, count=3, n=12)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out, logdir = tmp_path / "ddp.pt", tmp_path / "tb"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node",
           "2", "--master_addr", "127.0.0.1", "--master_port", str(port), "-m", "rig.cli",
           "train", "--data", str(data), "--model", MODEL, "--p", "1", "--epochs", "2",
           "--batch", "4", "--val", "exp-002", "--no-progress", "--out", str(out),
           "--logdir", str(logdir)]  # fmt: skip
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert len(list(logdir.glob("events.out.tfevents.*"))) == 1
    steps = load_state(state_path(out))["step"]  # 24 windows, 12 per rank, 4 per step
    assert steps == 6
    tb = scalars(logdir)
    assert [e.step for e in tb["train/loss"]] == list(range(1, steps + 1))
    best = load_checkpoint(out)["metrics"]  # the best validation's metrics, at its step
    logged = {e.step: e.value for e in tb["val/mae"]}
    assert sorted(logged) == [3, 6]
    assert logged[best["step"]] == pytest.approx(best["val_mae"], rel=1e-6)


def test_a_run_refused_for_its_data_leaves_no_event_files(tmp_path, capsys):
    bad = tmp_path / "notes.h5"
    bad.write_text("not an experiment file")
    out = tmp_path / "ckpt.pt"
    assert main(["train", "--data", str(bad), "--model", MODEL, "--p", "1", "--max-steps", "1",
                 "--no-progress", "--out", str(out)]) == 3  # fmt: skip
    assert str(bad) in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "ckpt.tb").exists()

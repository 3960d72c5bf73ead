"""Multi-process training: torchrun, DistributedDataParallel, gloo on CPU, 2 processes, rendezvous
on 127.0.0.1. The two processes end with bit-identical weights (a digest of every process's
parameters, all-gathered at the end, recorded in the checkpoint and tied to rank 0's saved
weights), and the training loss, pooled over both processes, falls. A stream model trained by
truncated BPTT (each process its own lanes) goes through DistributedDataParallel as well."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

from inference import models
from inference.checkpoint import load_checkpoint, load_state
from inference.train import param_digest, state_path
from tests._model_data import write_experiments


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun_train(data, out, *args: str) -> subprocess.CompletedProcess:
    """`rig train` in two gloo processes on 127.0.0.1; rank 0 alone reports."""
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
        "--master_addr", "127.0.0.1", "--master_port", str(free_port()),
        "-m", "rig.cli", "train", "--data", str(data), "--lr", "1e-3", "--val", "exp-002",
        "--no-progress", "--out", str(out), *args,
    ]  # fmt: skip
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def assert_ranks_hold_rank0s_saved_weights(out, name: str, history: int) -> None:
    """Both processes end with the same parameters, bit for bit, and that digest is the one of
    the weights rank 0 saved (raw weights, not the EMA)."""
    digests = load_checkpoint(out)["metrics"]["rank_param_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    model = models.build(name, history=history)
    model.load_state_dict(load_state(state_path(out), model_name=name)["model"])
    assert param_digest(model) == digests[0]


def test_torchrun_two_gloo_processes_train_identical_weights_and_the_loss_falls(tmp_path):
    data = tmp_path / "data"
    write_experiments(data, count=3, n=30)
    out = tmp_path / "ddp.pt"
    proc = torchrun_train(data, out, "--model", "resnet2d-s", "--p", "1", "--epochs", "2",
                          "--batch", "4")  # fmt: skip
    assert proc.stdout.count("trained resnet2d-s") == 1  # only rank 0 reports
    ckpt = load_checkpoint(out)
    assert ckpt["world_size"] == 2
    # 60 training windows, 30 per rank, 4 per step: 7 steps per epoch, 2 epochs
    metrics = ckpt["metrics"]
    assert metrics["step"] == 14
    assert_ranks_hold_rank0s_saved_weights(out, "resnet2d-s", 1)
    # the training loss (mean over both processes' steps of an epoch) falls: the second epoch's
    # is well under half the first's (measured 0.0142 -> 0.0036 N^2; the run is seeded)
    losses = [h["train_loss"] for h in metrics["history"]]
    assert len(losses) == 2
    assert losses[1] < 0.5 * losses[0], losses
    assert metrics["val_mae"] < 0.5  # labels are 0 .. 0.5 N: a finite, sane validation error


def test_torchrun_two_gloo_processes_train_a_stream_model_by_tbptt_to_identical_weights(tmp_path):
    """Each process walks lanes of its own (another seed); only DDP's all-reduce of the
    gradients, hooked on `SequenceForward`, keeps their weights equal."""
    data = tmp_path / "data"
    write_experiments(data, count=3, n=30)
    out = tmp_path / "stream.pt"
    proc = torchrun_train(data, out, "--model", "cgru-resnet2d-stream", "--p", "2", "--tbptt",
                          "4", "--epochs", "2", "--batch", "2")  # fmt: skip
    assert proc.stdout.count("trained cgru-resnet2d-stream") == 1
    ckpt = load_checkpoint(out)
    assert ckpt["world_size"] == 2 and ckpt["config"]["tbptt"] == 4
    # 60 labelled training frames, 2 lanes of 4 frames a step: 7 steps an epoch over both
    # processes, 3 each; 2 epochs
    metrics = ckpt["metrics"]
    assert metrics["step"] == 6
    assert_ranks_hold_rank0s_saved_weights(out, "cgru-resnet2d-stream", 2)
    losses = [h["train_loss"] for h in metrics["history"]]
    assert len(losses) == 2 and all(0 < loss < 1 for loss in losses), losses  # labels 0 .. 0.5 N

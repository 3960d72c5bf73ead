"""Multi-process training smoke test: torchrun, DistributedDataParallel, gloo on CPU, 2 processes,
rendezvous on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

from inference.checkpoint import load_checkpoint
from tests._model_data import write_experiments


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_gloo_processes_train_and_rank0_writes_checkpoint(tmp_path):
    data = tmp_path / "data"
    write_experiments(data, count=3, n=30)
    out = tmp_path / "ddp.pt"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
        "--master_addr", "127.0.0.1", "--master_port", str(free_port()),
        "-m", "rig.cli", "train", "--data", str(data), "--model", "resnet2d-s", "--p", "1",
        "--epochs", "2", "--batch", "4", "--lr", "1e-3", "--val", "exp-002", "--no-progress",
        "--out", str(out),
    ]  # fmt: skip
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("trained resnet2d-s") == 1  # only rank 0 reports
    ckpt = load_checkpoint(out)
    assert ckpt["world_size"] == 2
    # 60 training windows, 30 per rank, 4 per step: 7 steps per epoch, 2 epochs
    assert ckpt["metrics"]["step"] == 14
    assert ckpt["metrics"]["val_mae"] >= 0

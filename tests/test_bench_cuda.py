"""`rig bench cuda`: the one run of every CUDA check. Without a GPU it refuses, naming what is
missing, and `rig bench all` does not include it; with one, the estimator's CUDA path equals its
CPU path."""

from __future__ import annotations

import pytest
import torch

from rig import bench
from rig.bench import cuda
from rig.cli import main


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for a machine without CUDA")
def test_without_a_gpu_rig_bench_cuda_refuses_naming_what_is_missing(tmp_path, capsys):
    doc = tmp_path / "benchmarks.md"
    assert main(["bench", "cuda", "--write", "--doc", str(doc)]) == 2
    err = capsys.readouterr().err
    assert "no CUDA device" in err and torch.__version__ in err and "machine with a GPU" in err
    assert not doc.exists()


def test_rig_bench_all_runs_only_what_this_machine_can():
    assert "cuda" not in bench.NAMES and "cuda" in bench.DEVICE_ONLY


def test_the_cuda_checks_draw_weights_whose_estimates_differ_from_volume_to_volume(tmp_path):
    """Init weights give the stream model's estimates a spread of about 5e-8 N, where a wrong
    CUDA graph would pass a 1e-4 N equality; the drawn weights spread them over more than ten
    times the tolerance (measured 4.3e-3 N over three estimates; on the CPU here, the estimator
    the CUDA check compares against)."""
    import numpy as np

    ckpt = cuda.spread_checkpoint("cgru-resnet3d-stream", tmp_path / "s.pt")
    est = cuda.estimates(ckpt, "cpu", False, cuda.volumes(8))
    assert len(est) >= 2 and np.ptp(est) > 10 * cuda.EQUAL_N, est


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_a_gpu_the_estimators_cuda_path_equals_its_cpu_path(tmp_path):
    ckpt = cuda.spread_checkpoint("resnet4d", tmp_path / "r.pt")
    e = cuda.equality(ckpt, cuda.volumes(10))
    assert e["n"] >= 1 and e["spread"] > 10 * cuda.EQUAL_N and e["fp32"] <= cuda.EQUAL_N, e

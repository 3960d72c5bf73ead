"""`rig bench cuda`: every CUDA path of the stack in one run, for the few minutes a GPU is lent.

1. The streaming estimator on CUDA against the same estimator on the CPU (fp32, TF32 off; the
   CPU path equals the plain forward, tests/test_runtime.py and tests/test_stream_model.py), for
   each model: the same rendered volumes pushed into both, every estimate compared; bf16 on CUDA
   beside it, for its rounding.
2. Each model in a live `rig session --mock --estimate CKPT --estimate-device cuda` at the OCT
   rate: volumes estimated, latency, watchdog margins and sync (rig.bench.session.run_one).
3. Distributed training with NCCL: `torchrun --nproc_per_node 2 -m rig.cli train --device cuda`
   on three small labelled experiments the recorder's writer makes from the mock OCT's volumes;
   the ranks' weights identical. It needs two GPUs: NCCL
   refuses two ranks on one card, so a one-GPU machine says so and skips it.

Without a CUDA device it refuses at once, naming what is missing (exit 2).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from rig.bench import session
from rig.bench.session_measure import pct

MODELS = ("resnet4d", "cgru-resnet3d", "cgru-resnet3d-stream")  # the paper's two, the stream
EQUAL_N = 1e-4  # CUDA fp32 (TF32 off) against the CPU, N


class NoCuda(RuntimeError):
    """No CUDA device to run on: exit status 2."""

    exit_code = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", nargs="+", default=list(MODELS), help="zoo models")
    parser.add_argument("--duration", type=float, default=15.0, help="seconds per session (15)")
    parser.add_argument("--volumes", type=int, default=24, help="volumes per equality check")
    parser.add_argument("--no-ddp", action="store_true", help="skip the NCCL training run")
    parser.add_argument("--seed", type=int, default=5, help="experiment parameter draws")


def device_line() -> str:
    import torch

    if not torch.cuda.is_available():
        raise NoCuda(
            f"rig bench cuda: no CUDA device (torch {torch.__version__}, built for CUDA "
            f"{torch.version.cuda}): run it on a machine with a GPU"
        )
    p = torch.cuda.get_device_properties(0)
    return (
        f"GPU: {p.name} (compute capability {p.major}.{p.minor}, {p.total_memory / 2**30:.0f} GiB; "
        f"{torch.cuda.device_count()} device(s)), torch {torch.__version__}, CUDA "
        f"{torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}"
    )


def spread_checkpoint(name: str, path: Path, seed: int = 1) -> Path:
    """A checkpoint of `name` with weights and batch-norm statistics drawn at random: init
    leaves every output near 0 N, where a wrong graph could agree with a right one."""
    import torch

    from inference import checkpoint

    session.random_checkpoint(name, path)
    ckpt = checkpoint.load_checkpoint(path)
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, v in ckpt["state_dict"].items():
        if not v.is_floating_point():
            state[key] = v
        elif key.endswith("running_var"):
            state[key] = torch.rand(v.shape, generator=g) + 0.5
        elif key.endswith("running_mean"):
            state[key] = torch.randn(v.shape, generator=g) * 0.1
        else:
            state[key] = torch.randn(v.shape, generator=g) * 0.2
    checkpoint.save({**ckpt, "state_dict": state}, path)
    return path


def volumes(n: int, shape=(32, 32, 430), seed: int = 0) -> list[np.ndarray]:
    """Rendered volumes of a surface pressed deeper and shallower (estimates that differ)."""
    from mocks.oct.render import Surface, render

    depth = 0.2 + 0.15 * np.sin(np.arange(n) / 3.0)
    return [
        render(Surface(indentation_mm=float(d)), shape, seed=seed + i) for i, d in enumerate(depth)
    ]


def estimates(ckpt: Path, device: str, bf16: bool, vols: list[np.ndarray]) -> np.ndarray:
    from inference.runtime import StreamingEstimator

    est = StreamingEstimator.from_checkpoint(ckpt, device, bf16=bf16)
    out = []
    for i, v in enumerate(vols):
        est.push(v, i, 0)
        if est.ready():
            out.append(est.estimate())
    return np.array(out)


def equality(ckpt: Path, vols: list[np.ndarray]) -> dict:
    import torch

    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    cpu = estimates(ckpt, "cpu", False, vols)
    gpu = estimates(ckpt, "cuda", False, vols)
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    bf16 = estimates(ckpt, "cuda", True, vols)
    return {"n": len(cpu), "fp32": float(np.max(np.abs(gpu - cpu))),
            "bf16": float(np.max(np.abs(bf16 - cpu))), "spread": float(np.ptp(cpu))}  # fmt: skip


def synthetic_experiments(folder: Path, count: int = 3, n: int = 60) -> Path:
    """`count` labelled experiment files of `n` volumes, written by the recorder's writer: the
    mock OCT's surface indented in proportion to a smooth force (the label). A recorded mock
    session would need the tool calibration first for true labels (minutes of device time)."""
    from mocks.oct.render import Surface, render
    from recorder.writer import ExperimentWriter

    folder.mkdir(parents=True, exist_ok=True)
    for k in range(count):
        force = 0.25 * (1 - np.cos(2 * np.pi * np.arange(n) / 60.0 * (0.5 + 0.1 * k)))
        w = ExperimentWriter(folder / f"exp-{k:03d}.h5", session_id="bench-cuda",
                             experiment_index=k, rig_config_text="", trajectory_json="{}",
                             software_version="bench", volume_shape=(32, 32, 430))  # fmt: skip
        for i, f in enumerate(force):
            t_ns = i * 16_666_667
            w.append_volume(i, t_ns, t_ns, render(Surface(indentation_mm=0.8 * f), (32, 32, 430),
                                                  seed=100 * k + i))  # fmt: skip
            w.append_label(float(f), (0.0, 0.0, float(f)), True)
        w.close("complete")
    return folder


def ddp(out: Path) -> str:
    """Two NCCL ranks train resnet2d-s on synthetic labelled experiments."""
    import torch

    from inference.checkpoint import load_checkpoint

    if torch.cuda.device_count() < 2:
        return (
            f"NCCL training: not run, {torch.cuda.device_count()} GPU here (NCCL takes one "
            "card per rank; two are needed)"
        )
    data = synthetic_experiments(out / "ddp-data")
    ckpt = out / "ddp.pt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node",
           "2", "--master_addr", "127.0.0.1", "--master_port", str(session.free_port()), "-m",
           "rig.cli", "train", "--data", str(data), "--model", "resnet2d-s", "--p", "1",
           "--epochs", "2", "--batch", "8", "--device", "cuda", "--val", "exp-002",
           "--no-progress", "--out", str(ckpt)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    if proc.returncode != 0:
        return f"NCCL training: **failed** (exit {proc.returncode}): {proc.stderr[-600:]!r}"
    m = load_checkpoint(ckpt)["metrics"]
    digests = m.get("rank_param_digests", [])
    same = len(digests) == 2 and digests[0] == digests[1]
    return (
        f"NCCL training (2 ranks, resnet2d-s, {m['step']} steps): the ranks' weights "
        f"{'identical' if same else '**differ**'} ({', '.join(digests)}); validation MAE "
        f"{1e3 * m['val_mae']:.1f} mN"
    )


def run(args: argparse.Namespace) -> str:
    from inference.models import NAMES
    from rig.cli import UsageError

    unknown = [m for m in args.models if m not in NAMES]
    if unknown:
        raise UsageError(f"--models {' '.join(unknown)}: not in the model zoo ({', '.join(NAMES)})")
    lines = [device_line(), ""]
    out = Path(tempfile.mkdtemp(prefix="rig-bench-cuda-"))
    ctx = session.context(out, None, args.seed)
    try:
        vols = volumes(args.volumes)
        lines += [
            "### The streaming estimator on CUDA against the CPU (the same rendered volumes)",
            "",
            f"| model | estimates | CPU spread (N) | fp32, TF32 off: max diff (N) | within "
            f"{EQUAL_N:g} N | bf16: max diff (N) |",
            "|---|---:|---:|---:|---|---:|",
        ]
        ckpts = {}
        for name in args.models:
            e = equality(spread_checkpoint(name, out / f"{name}-spread.pt"), vols)
            # the sessions run init weights: estimates near 0 N stay clear of the estimate stop
            ckpts[name] = session.random_checkpoint(name, out / f"{name}.pt")
            lines.append(
                f"| {name} | {e['n']} | {e['spread']:.3g} | {e['fp32']:.2g} | "
                f"{'yes' if e['fp32'] <= EQUAL_N else '**no**'} | {e['bf16']:.2g} |"
            )
        results = [
            session.run_one(
                ctx, f"cuda-{name}", args.duration, ckpts[name], extra=("--estimate-device", "cuda")
            )  # fmt: skip
            for name in args.models
        ]
        lines += [
            "",
            f"### Live sessions: `rig session --mock --experiments 1 --duration {args.duration:g} "
            f"--estimate CKPT --estimate-device cuda` (seed {args.seed}, random-init weights)",
            "",
            *session.session_rows(results, ctx["limits"]),
            "",
        ]
        for r in results:
            if "volumes" in r:
                share = r["estimated"] / max(1, r["volumes"])
                lat = r["estimate_latency_ms"]
                lines.append(
                    f"- {r['sid']}: {100 * share:.1f} % of the volumes estimated (budget 99 %), "
                    f"latency p99 {pct(lat, 99):.1f} ms (budget 16.7 ms)"
                )
        lines += ["", ddp(out) if not args.no_ddp else "NCCL training: skipped (--no-ddp)"]
    finally:
        shutil.rmtree(ctx["names_dir"], ignore_errors=True)
        shutil.rmtree(out, ignore_errors=True)
    return "\n".join(lines)

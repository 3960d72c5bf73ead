"""`rig bench models`: trainable parameters and batch-1 forward latency of every model, CPU fp32
and bf16 autocast (random weights, random input, eval mode, after warm-up runs; median and p90)."""

from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reps", type=int, default=5, help="timed runs per model and precision")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--p", type=int, default=6, help="history (frames per window)")
    parser.add_argument("--models", nargs="*", default=None, help="a subset of the names")
    parser.add_argument("--device", default="cpu")


def _time(model, x, reps: int, warmup: int, bf16: bool, device) -> list[float]:
    import torch

    out = []
    with torch.inference_mode(), torch.autocast(device.type, torch.bfloat16, enabled=bf16):
        for i in range(warmup + reps):
            t0 = time.perf_counter()
            model(x)
            if device.type == "cuda":
                torch.cuda.synchronize()
            if i >= warmup:
                out.append((time.perf_counter() - t0) * 1e3)
    return out


def run(args: argparse.Namespace) -> str:
    import numpy as np
    import torch

    from inference import models

    device = torch.device(args.device)
    names = args.models or models.NAMES
    rows = [
        f"Batch 1, p = {args.p}, {torch.get_num_threads()} threads, {args.reps} timed runs after "
        f"{args.warmup} warm-up runs; latency in ms (min / median / p90; the machine is shared, min is the least disturbed).\n",
        "| model | input | trainable parameters | fp32 | bf16 autocast |",
        "|---|---|---:|---:|---:|",
    ]
    torch.manual_seed(0)
    for name in names:
        model = models.build(name, history=args.p).to(device).eval()
        x = torch.rand(1, *models.input_shape(name, args.p), device=device)
        cells = []
        for bf16 in (False, True):
            t = _time(model, x, args.reps, args.warmup, bf16, device)
            cells.append(f"{min(t):.1f} / {np.median(t):.1f} / {np.percentile(t, 90):.1f}")
        shape = "x".join(map(str, x.shape[1:]))
        rows.append(f"| {name} | {models.INPUTS[name]} {shape} | "
                    f"{models.count_parameters(model):,} | {cells[0]} | {cells[1]} |")  # fmt: skip
    return "\n".join(rows) + "\n"

"""`rig export`: a checkpoint as an ONNX or TorchScript file for runtimes outside the stack (see
inference/export.py and docs/export.md).

The file holds the window model (input `window` (batch, T, *frame) float32 as the preprocessing
yields it, output `force_n` (batch,) in N), or with --step a stream model's recurrent step (inputs
`frame`, `state`; outputs `force_n`, `state_out`), and the metadata to feed it (model, p, f,
representation, preprocessing, the checkpoint's sha256, the stack version). It is checked against
the checkpoint's own forward before it is written; an existing --out is refused without --force.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from inference.export import DEFAULT_XY, FORMATS

    parser.add_argument("--checkpoint", required=True, help="checkpoint written by rig train")
    parser.add_argument("--format", required=True, choices=FORMATS, help="file format")
    parser.add_argument("--out", required=True, help="the exported file (.onnx or .pt)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")
    parser.add_argument(
        "--step", action="store_true",
        help="a stream model's recurrent step (frame, state -> force_n, state_out) instead of "
        "its window form",
    )  # fmt: skip
    parser.add_argument(
        "--volume-xy", type=int, nargs=2, default=list(DEFAULT_XY), metavar=("X", "Y"),
        help="volume x, y of the OCT stream ([oct] shape); the frame shape is fixed in the file",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from inference.export import export_checkpoint
    from rig.cli import UsageError

    x, y = args.volume_xy
    if not (1 <= x <= 4096 and 1 <= y <= 4096):
        raise UsageError(f"--volume-xy {x} {y}: each must be 1..4096 (as [oct] shape)")
    # a file that is not one of our checkpoints raises inference.checkpoint.CheckpointError
    # (exit 3); an existing --out FileExistsError (exit 3); a missing extra ExportUnavailable
    # (exit 2); a model the format cannot hold ExportError (exit 1)
    form = "step" if args.step else "window"
    meta = export_checkpoint(args.checkpoint, args.format, args.out, args.force, (x, y), form)
    shape = "x".join(str(s) for s in meta["input_shape"])
    extra = f", opset {meta['opset']}" if "opset" in meta else ""
    if form == "step":
        state = "x".join(str(s) for s in meta["state_shape"])
        what = (f"inputs frame {shape} and state {state} float32 (zeros to start), outputs "
                f"force_n (batch,) N and state_out; {meta['warmup']} frames before the first "
                f"estimate")  # fmt: skip
    else:
        what = f"input {meta['input']} {shape} float32, output {meta['output']} (batch,) N"
    print(
        f"exported {meta['model']} ({args.format}{extra}) to {args.out}: {what}; max difference "
        f"from the checkpoint {meta['max_diff_n']:.2g} N"
    )
    return 0

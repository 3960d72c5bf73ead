"""`rig evaluate`: the paper's metrics of a checkpoint on experiments (see inference/evaluate.py).

Prints the table as Markdown; `--out STEM` writes STEM.md and STEM.json (default: into --plots as
evaluation.md/.json when --plots is given).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="checkpoint written by rig train")
    parser.add_argument("--data", nargs="+", required=True, help="experiment files or folders")
    parser.add_argument("--compare", default=None, help="a second checkpoint: Wilcoxon test")
    parser.add_argument("--plots", default=None, help="folder for the regression plots (PNG)")
    parser.add_argument("--out", default=None, help="write the table to OUT.md and OUT.json")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--cache-dir", default=None, help="preprocessing cache (default: beside data)"
    )


def run(args: argparse.Namespace) -> int:
    # a file that is not one of our checkpoints raises inference.checkpoint.CheckpointError
    # (nothing in it runs) before any data is read; rig.cli prints it as one line, exit status 3
    import sys

    from inference.evaluate import evaluate, to_markdown, write_report

    # progress on stderr: reading and preprocessing the volumes takes tens of seconds, and the
    # report on stdout stays what a script reads
    report = evaluate(args.checkpoint, args.data, args.compare, args.plots, args.device,
                      args.cache_dir, log=lambda text: print(text, file=sys.stderr, flush=True))  # fmt: skip
    print(to_markdown(report), end="")
    stem = args.out or (Path(args.plots) / "evaluation" if args.plots else None)
    if stem is not None:
        for path in write_report(report, Path(stem)):
            print(f"wrote {path}")
    return 0

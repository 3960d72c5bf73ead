"""`rig train`: train one of the paper's models on recorded experiments (see inference/train.py).

Multi-GPU: `torchrun --nproc_per_node N -m rig.cli train ... --device cuda` (one process per GPU,
DistributedDataParallel; `--batch` is per process).

TensorBoard scalars (loss, learning rate, validation MAE/rMAE/PCC, throughput; docs/training.md)
go to `--logdir` (default `<out stem>.tb/` beside --out; `tensorboard --logdir DIR` shows them);
`--no-tensorboard` writes none. Without the 'tensorboard' extra an explicit --logdir is refused
(exit 2) and the default one is skipped with a warning. The progress bar stays either way.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from inference.models import NAMES

    parser.add_argument("--data", nargs="+", required=True, help="experiment files or folders")
    parser.add_argument("--model", required=True, choices=NAMES)
    parser.add_argument(
        "--p", type=int, default=6,
        help="history: frames per window (a stateful *-stream model: warm-up frames after a reset)",
    )  # fmt: skip
    parser.add_argument("--f", type=int, default=0, help="horizon: frames ahead of the window")
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    parser.add_argument("--batch", type=int, default=8, help="samples per step (per process)")
    parser.add_argument("--lr", type=float, default=5e-5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--val", nargs="*", default=[], help="validation experiments (file stems)")
    parser.add_argument(
        "--folds", type=int, default=None, help="k-fold by experiment: K folds (with --fold)"
    )
    parser.add_argument(
        "--fold", type=int, default=None, help="train with fold I (0..K-1) held out for testing"
    )
    parser.add_argument("--val-every", type=int, default=1, help="validate every N epochs")
    parser.add_argument("--pseudo", action="store_true", help="feed pseudo volumes (volume models)")
    parser.add_argument(
        "--cache-dir", default=None, help="preprocessing cache (default: beside data)"
    )
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--resume", action="store_true", help="continue from <out>.last.pt")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--out", required=True, help="checkpoint path (best by validation MAE)")
    parser.add_argument(
        "--logdir",
        default=None,
        help="TensorBoard event files (default: <out stem>.tb beside --out)",
    )
    parser.add_argument("--no-tensorboard", action="store_true", help="write no TensorBoard logs")
    parser.add_argument(
        "--tbptt", type=int, default=16,
        help="a *-stream model: frames per truncated back-propagation segment (docs/training.md)",
    )  # fmt: skip


def held_out_fold(data: list[str], folds: int | None, fold: int | None) -> tuple[list, list]:
    """(training files, held-out test files) of fold `fold` of `folds`, by experiment file."""
    from inference.data import find_experiments, kfold
    from rig.cli import UsageError

    if (folds is None) != (fold is None):
        raise UsageError("--folds K and --fold I go together")
    paths = [str(p) for p in find_experiments(data)]
    if folds is None:
        return paths, []
    try:
        return kfold(paths, folds, fold)
    except ValueError as e:
        raise UsageError(f"--folds {folds} --fold {fold}: {e}") from None


def check_val(data: list[str], val: list[str]) -> None:
    """Every --val names exactly one experiment of --data (UsageError naming it otherwise),
    checked before anything trains."""
    from pathlib import Path

    from inference.data import split
    from rig.cli import UsageError

    try:
        split([Path(p) for p in data], val)
    except ValueError as e:
        raise UsageError(str(e)) from None


def logdir_of(args: argparse.Namespace) -> tuple[str | None, bool]:
    """(logdir, optional): where the TensorBoard files go, and whether a missing tensorboard
    package only warns (the default folder) rather than refuses (an explicit --logdir)."""
    from inference.train import default_logdir
    from rig.cli import UsageError

    if args.no_tensorboard:
        if args.logdir is not None:
            raise UsageError(f"--logdir {args.logdir} and --no-tensorboard: choose one")
        return None, False
    if args.logdir is not None:
        return args.logdir, False
    return str(default_logdir(args.out)), True


def run(args: argparse.Namespace) -> int:
    from inference.train import TrainConfig, train

    logdir, optional = logdir_of(args)
    data, test = held_out_fold(args.data, args.folds, args.fold)
    check_val(data, args.val)
    if test:
        print(f"fold {args.fold} of {args.folds}: {len(test)} experiments held out for testing:")
        for path in test:
            print(f"  {path}")
    cfg = TrainConfig(
        data=data, model=args.model, out=args.out, p=args.p, f=args.f, epochs=args.epochs,
        max_steps=args.max_steps, batch=args.batch, lr=args.lr, seed=args.seed,
        device=args.device, val=args.val, resume=args.resume, pseudo=args.pseudo,
        val_every=args.val_every, cache_dir=args.cache_dir, workers=args.workers,
        progress=not args.no_progress, logdir=logdir, logdir_optional=optional,
        tbptt=args.tbptt,
    )  # fmt: skip
    # --resume with a state that is not ours raises inference.checkpoint.CheckpointError (nothing
    # in it runs); rig.cli prints it as one line, exit status 3
    result = train(cfg)
    if result:
        mae = result.get("val_mae")
        shown = f", validation MAE {mae * 1e3:.2f} mN" if mae is not None else ""
        print(f"trained {args.model}: {result['steps']} steps{shown}; checkpoint {args.out}")
        if result.get("logdir"):
            print(f"TensorBoard: tensorboard --logdir {result['logdir']}")
    return 0

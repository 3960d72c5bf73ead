"""`rig study`: models against each other across folds (by experiment) and seeds.

    rig study --data DIR... --models resnet2d-s,cgru-resnet2d --folds 5 --seeds 2 \
        --max-steps 2000 --jobs 2 --out study/
    rig study --recipe mock-2d --out study-2d/      # records (or reuses) the mock dataset
    rig study --check-labels TRUTH --data DIR --out DIR   # labels and offsets against the truth

Each run (model x fold x seed) is `rig train --folds K --fold i --seed s` and the evaluation of
its held-out fold, cached in OUT/runs/<model>-f<i>-s<s>/ (see rig/study/runs.py); the report is
OUT/study.md, OUT/study.json and OUT/figures/ (rig/study/report.py). docs/study.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.study.recipes import RECIPES

    parser.add_argument("--data", nargs="+", default=None, help="experiment files or folders")
    parser.add_argument("--models", default=None, help="comma-separated model names")
    parser.add_argument("--recipe", choices=sorted(RECIPES), default=None,
                        help="a standard mock study (docs/study.md): its data, models, steps")  # fmt: skip
    parser.add_argument("--folds", type=int, default=None, help="K folds by experiment (5)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per model and fold (1)")
    steps = parser.add_mutually_exclusive_group()
    steps.add_argument("--max-steps", type=int, default=None, help="training steps per run")
    steps.add_argument("--epochs", type=int, default=None, help="epochs per run (100)")
    parser.add_argument("--p", type=int, default=6, help="history: frames per window")
    parser.add_argument("--f", type=int, default=0, help="horizon: frames ahead of the window")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--tbptt", type=int, default=16,
                        help="*-stream models: frames per back-propagation segment")  # fmt: skip
    parser.add_argument("--lr", type=float, default=5e-5)
    parser.add_argument("--val", type=int, default=0,
                        help="training experiments per fold kept for checkpoint selection "
                             "(0: the final weights)")  # fmt: skip
    parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    parser.add_argument("--jobs", type=int, default=None,
                        help="runs in parallel, one process each (1; a recipe: its own)")  # fmt: skip
    parser.add_argument("--nproc", type=int, default=1,
                        help="processes per run: torchrun with N GPUs (or CPU ranks) per run")  # fmt: skip
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads per run (default: cores // jobs)")  # fmt: skip
    parser.add_argument("--truth", default=None,
                        help="the mock's truth file: add the label check to the report")  # fmt: skip
    parser.add_argument("--check-labels", metavar="TRUTH", default=None,
                        help="only check --data against this truth file: labels, images, the "
                             "offsets a p-frame window cannot avoid")  # fmt: skip
    parser.add_argument("--dataset-dir", default=None,
                        help="where recipes keep their recorded data (default: ~/.cache/octforce-rig)")  # fmt: skip
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--report-only", action="store_true",
                        help="write the report from the runs finished so far; run nothing")  # fmt: skip
    parser.add_argument("--out", required=True, help="study folder")


def _settings(args: argparse.Namespace, recipe):
    from rig.cli import UsageError
    from rig.study.runs import Settings

    models = args.models.split(",") if args.models else list(recipe.models if recipe else [])
    models = [m.strip() for m in models if m.strip()]
    if not models:
        raise UsageError("--models: name at least one model (or a --recipe)")

    def pick(value, key, default):
        return value if value is not None else (getattr(recipe, key) if recipe else default)

    max_steps = args.max_steps
    if max_steps is None and args.epochs is None and recipe is not None:
        max_steps = recipe.max_steps
    return Settings(
        models=tuple(models), folds=pick(args.folds, "folds", 5), seeds=pick(args.seeds, "seeds", 1),
        max_steps=max_steps, epochs=args.epochs or 100, p=args.p, f=args.f, batch=args.batch,
        lr=args.lr, val=args.val, nproc=args.nproc, device=pick(args.device, "device", "cpu"),
        tbptt=args.tbptt,
    )  # fmt: skip


def _truth_checks(files: list[str], truth: str, out: Path, p: int, plots: bool) -> dict:
    """Labels and depth maps against the truth, the window oracles at the study's p and the
    sweep over p (rig.study.labels, .images, .oracle); the label figure when plots."""
    from rig.study import images, labels, oracle

    lc = labels.label_check(files, truth)
    if plots:
        labels.figure(lc, out / "figures" / "labels-vs-truth.png")
    return {**labels.public(lc), "images": images.image_check(files, truth, out / "cache"),
            "oracle": oracle.oracle_offsets(files, truth, p),
            "sweep": oracle.sweep(files, truth, sorted({1, p, 30, 180}))}  # fmt: skip


def _truth_markdown(lc: dict) -> str:
    from rig.study import images, labels, oracle

    return "\n".join([labels.to_markdown(lc), images.to_markdown(lc["images"]),
                      oracle.to_markdown(lc["oracle"]), oracle.sweep_markdown(lc["sweep"])])  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from rig.cli import UsageError
    from rig.study import oracle, recipes, report, runs

    out = Path(args.out)
    if args.check_labels:
        if not args.data:
            raise UsageError("--check-labels TRUTH needs --data (the experiments of that session)")
        if not Path(args.check_labels).is_file():
            raise UsageError(f"--check-labels {args.check_labels}: no such truth file")
        from inference.data import find_experiments

        files = [str(p) for p in find_experiments(args.data)]
        out.mkdir(parents=True, exist_ok=True)
        lc = _truth_checks(files, args.check_labels, out, args.p, not args.no_plots)
        text = _truth_markdown(lc)
        (out / "labels.md").write_text(text)
        (out / "labels.json").write_text(json.dumps(lc, indent=2, default=float))
        print(text, end="")
        print(f"wrote {out / 'labels.md'}")
        return 0
    recipe = recipes.RECIPES[args.recipe] if args.recipe else None
    truth = args.truth
    data = args.data
    if recipe is not None and data is None:
        data, rec_truth = recipes.dataset(recipe, args.dataset_dir)
        truth = truth or (rec_truth if Path(rec_truth).is_file() else None)
    if not data:
        raise UsageError("--data: name experiment files or folders (or a --recipe)")
    if truth is not None and not Path(truth).is_file():
        raise UsageError(f"--truth {truth}: no such truth file")
    settings = _settings(args, recipe)
    try:
        study = runs.plan(data, settings, out)
    except runs.StudyError as e:
        raise UsageError(str(e)) from None
    print(f"study: {len(study.data)} experiments in {settings.folds} folds, models "
          f"{', '.join(settings.models)}, {settings.seeds} seed(s) -> {out}")  # fmt: skip
    failed = None
    try:
        if args.report_only:
            missing = [r.name for r in study.runs if runs.finished(study, r) is None]
            if missing:
                print(f"report of the finished runs; {len(missing)} not finished: "
                      f"{', '.join(missing)}")  # fmt: skip
        else:
            jobs = args.jobs if args.jobs is not None else (recipe.jobs if recipe else 1)
            runs.run_all(study, jobs, args.threads)
    except runs.StudyError as e:
        raise UsageError(str(e)) from None
    except runs.RunFailed as e:
        failed = e
    plots = not args.no_plots
    lc = _truth_checks(study.data, truth, out, settings.p, plots) if truth else None
    rep = report.write(out, list(settings.models), lc, plots=plots,
                       title=f"Study: {args.recipe or ', '.join(settings.models)}")  # fmt: skip
    if lc is not None:  # the truth's side, after the models' tables
        extra = "\n" + _truth_markdown(lc)
        if plots:
            plans = {r["experiment"]: r for r in lc["rows"]}
            fig = oracle.figure(lc["oracle"], rep["bias"], plans, out / "figures" / "offsets.png")
            extra += (f"\n![offsets]({fig.relative_to(out)})\n"
                      "![labels against the truth](figures/labels-vs-truth.png)\n")  # fmt: skip
        with open(out / "study.md", "a") as f:
            f.write(extra)
    print(report.to_markdown(rep, "Study").split("\n## ")[0])
    print(f"wrote {out / 'study.md'}, {out / 'study.json'}")
    if failed is not None:
        raise failed
    return 0

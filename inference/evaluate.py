"""Evaluation as the paper reports it: MAE in mN with its 25th/75th percentiles, relative MAE
(MAE / std of the targets), Pearson's r, R²; the Wilcoxon signed-rank test between two models'
absolute errors on the same labelled frames; the regression plot with the residual histogram."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

MN = 1e3  # N -> mN


def predict(model, dataset, device="cpu", batch: int = 32) -> tuple[np.ndarray, ...]:
    """(targets, predictions) in N over a dataset, in its order (torch imported here: the
    metrics need only numpy)."""
    import torch
    from torch.utils.data import DataLoader

    model.eval()
    ys, ps = [], []
    with torch.no_grad():  # inference only: no graph kept (and .numpy() needs none)
        for x, y in DataLoader(dataset, batch_size=batch, shuffle=False):
            ps.append(model(x.to(device)).float().cpu())
            ys.append(y)
    if not ys:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    return torch.cat(ys).numpy(), torch.cat(ps).numpy()


def metrics(y: np.ndarray, yhat: np.ndarray) -> dict:
    """Metrics of predictions `yhat` against targets `y` (both in N)."""
    y, yhat = np.asarray(y, np.float64), np.asarray(yhat, np.float64)
    if len(y) < 2:
        raise ValueError(f"metrics need at least 2 samples, got {len(y)}")
    err = np.abs(yhat - y)
    std = float(np.std(y))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r = float(np.corrcoef(y, yhat)[0, 1]) if np.std(yhat) > 0 and std > 0 else float("nan")
    return {
        "n": int(len(y)),
        "mae_mN": float(err.mean() * MN),
        "p25_mN": float(np.percentile(err, 25) * MN),
        "p75_mN": float(np.percentile(err, 75) * MN),
        "rel_mae": float(err.mean() / std) if std > 0 else float("nan"),
        "pearson_r": r,
        "r2": 1 - float(np.sum((y - yhat) ** 2)) / ss_tot if ss_tot > 0 else float("nan"),
    }


def wilcoxon(err_a: np.ndarray, err_b: np.ndarray) -> dict:
    """Two-sided Wilcoxon signed-rank test on paired absolute errors."""
    from scipy.stats import wilcoxon as _w

    res = _w(err_a, err_b)
    return {"statistic": float(res.statistic), "p_value": float(res.pvalue), "n": len(err_a)}


def predictions(checkpoint: str | Path, data: Sequence[str], device: str = "cpu",
                cache_dir=None, loaded=None, log=None) -> dict:  # fmt: skip
    """{(experiment, frame): (target, prediction)} of a checkpoint over the experiments in data.
    `loaded`: the (model, checkpoint dict) of `inference.checkpoint.load_model`, when read."""
    from inference.checkpoint import load_model
    from inference.data import ForceDataset, Preprocessing, find_experiments

    say = log or (lambda text: None)
    model, ckpt = loaded if loaded is not None else load_model(checkpoint, device)
    files = find_experiments(data)
    t0 = time.monotonic()
    say(f"{checkpoint}: {ckpt['model']} over {len(files)} experiment(s): reading and "
        f"preprocessing their volumes ({ckpt['representation']}; cached for the next run)")  # fmt: skip
    ds = ForceDataset(files, ckpt["representation"], ckpt["p"], ckpt["f"],
                      Preprocessing(**ckpt["preprocessing"]), cache_dir)  # fmt: skip
    say(f"{checkpoint}: estimating {len(ds)} windows on {device} "
        f"({time.monotonic() - t0:.1f} s so far)")  # fmt: skip
    if getattr(model, "stateful", False):  # as the estimator runs it (inference.sequences)
        from inference.sequences import predict_stream

        y, yhat, keys = predict_stream(model, ds, device)
    else:
        y, yhat = predict(model, ds, device)
        keys = [ds.key(i) for i in range(len(ds))]
    say(f"{checkpoint}: done in {time.monotonic() - t0:.1f} s")
    return {"checkpoint": str(checkpoint), "model": ckpt["model"], "p": ckpt["p"],
            "f": ckpt["f"], "representation": ckpt["representation"],
            "keys": keys, "y": y, "yhat": yhat}  # fmt: skip


def evaluate(checkpoint, data, compare=None, plots=None, device="cpu", cache_dir=None,
             log=None) -> dict:  # fmt: skip
    """The report: metrics of `checkpoint` (and of `compare`, with the Wilcoxon test on the frames
    both models labelled) over the experiments in `data`; plots written under `plots`. Both
    checkpoints are read (and refused, `inference.checkpoint.CheckpointError`) before any data."""
    from inference.checkpoint import load_model

    paths = [checkpoint] if compare is None else [checkpoint, compare]
    loaded = [load_model(p, device) for p in paths]
    runs = [predictions(p, data, device, cache_dir, m, log)
            for p, m in zip(paths, loaded, strict=True)]  # fmt: skip
    report: dict = {"data": [str(d) for d in data], "models": []}
    for run in runs:
        report["models"].append({k: run[k] for k in ("checkpoint", "model", "p", "f",
                                 "representation")} | metrics(run["y"], run["yhat"]))  # fmt: skip
    if compare is not None:
        a, b = ({k: i for i, k in enumerate(r["keys"])} for r in runs)
        common = sorted(set(a) & set(b))
        ia, ib = [a[k] for k in common], [b[k] for k in common]
        ea = np.abs(runs[0]["yhat"][ia] - runs[0]["y"][ia])
        eb = np.abs(runs[1]["yhat"][ib] - runs[1]["y"][ib])
        report["wilcoxon"] = wilcoxon(ea, eb)
    if plots is not None:
        report["plots"] = [str(regression_plot(r["y"], r["yhat"], Path(plots), r["model"],
                                               i)) for i, r in enumerate(runs)]  # fmt: skip
    return report


def regression_plot(y, yhat, folder: Path, title: str, index: int = 0) -> Path:
    """The paper's figure: targets vs predictions with the fitted line (left), residuals (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y, yhat = np.asarray(y) * MN, np.asarray(yhat) * MN
    folder.mkdir(parents=True, exist_ok=True)
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(10, 4.2))
    ax.scatter(y, yhat, s=6, alpha=0.5)
    slope, icpt = np.polyfit(y, yhat, 1)
    lo, hi = float(min(y.min(), yhat.min())), float(max(y.max(), yhat.max()))
    ax.plot([lo, hi], [slope * lo + icpt, slope * hi + icpt], "r-", label=f"fit {slope:.3f}x")
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="identity")
    r2 = metrics(y / MN, yhat / MN)["r2"]
    ax.set(xlabel="target force (mN)", ylabel="predicted force (mN)", title=f"{title}, R² {r2:.3f}")
    ax.legend()
    hx.hist(yhat - y, bins=40)
    hx.set(xlabel="residual (mN)", ylabel="count", title="residuals")
    fig.tight_layout()
    path = folder / f"regression-{index}-{title}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def to_markdown(report: dict) -> str:
    rows = ["| model | checkpoint | n | MAE (mN) [p25, p75] | rel. MAE | Pearson r | R² |",
            "|---|---|---|---|---|---|---|"]  # fmt: skip
    for m in report["models"]:
        rows.append(
            f"| {m['model']} | {Path(m['checkpoint']).name} | {m['n']} | {m['mae_mN']:.2f} "
            f"[{m['p25_mN']:.2f}, {m['p75_mN']:.2f}] | {m['rel_mae']:.4f} | "
            f"{m['pearson_r']:.4f} | {m['r2']:.4f} |"
        )
    if "wilcoxon" in report:
        w = report["wilcoxon"]
        rows.append(f"\nWilcoxon signed-rank test on absolute errors ({w['n']} paired frames): "
                    f"statistic {w['statistic']:.1f}, p = {w['p_value']:.3g}")  # fmt: skip
    return "\n".join(rows) + "\n"


def write_report(report: dict, stem: Path) -> tuple[Path, Path]:
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    md, js = stem.with_suffix(".md"), stem.with_suffix(".json")
    md.write_text(to_markdown(report))
    js.write_text(json.dumps(report, indent=2))
    return md, js

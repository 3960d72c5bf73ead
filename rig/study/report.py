"""The study's report from its finished runs: DIR/study.md, DIR/study.json and DIR/figures/.

Per model: MAE, relative MAE, Pearson r and R² as mean ± sd over its runs (folds x seeds), and
the same metrics pooled over every held-out frame (each frame's prediction averaged over the
seeds). Between every two models: the paired Wilcoxon signed-rank test on the absolute errors of
the held-out frames both labelled. Per held-out experiment and model: the mean residual (bias),
which tells an offset per experiment from noise. Figures: regression per model, error against
force, bias per experiment.
"""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path

import numpy as np

from rig.study.runs import METRICS, PREDICTIONS, RUNS

MN = 1e3
METRIC_KEYS = ("mae_mN", "rel_mae", "pearson_r", "r2")

# The paper's model classes (Gessert et al., MedIA 2020) by the model's input.
CLASS_OF_INPUT = {"depth1": "2D", "depth": "2D+t", "volume1": "3D", "volume": "3D+t"}
FOUR_D = {"resnet4d", "facresnet4d"}

# The paper's own figures for its phantom dataset A (Gessert et al., MedIA 2020, tables 2-4:
# MAE in mN, rMAE = MAE / sd of the labels, PCC), per registry model it reports; models it does
# not report get an empty column. Its rMAE column is printed there in units of 1e-3.
_PAPER_A = {
    "resnet4d": (11.9, 42.7, 0.9984), "facresnet4d": (12.3, 44.2, 0.9982),
    "resnet3d-gru": (19.1, 68.4, 0.9947), "cgru-resnet3d": (11.7, 42.3, 0.9980),
    "resnet3d-lstm": (16.9, 60.6, 0.9954), "clstm-resnet3d": (11.9, 42.9, 0.9981),
    "resnet3d-st": (21.9, 78.8, 0.9898), "resnet3d-st-w": (21.1, 75.6, 0.9904),
    "resnet3d-st-d": (21.2, 76.1, 0.9904), "facresnet3d-st": (21.4, 76.8, 0.9893),
    "resnet2d-gru": (30.8, 110.0, 0.9859), "cgru-resnet2d": (23.3, 83.7, 0.9885),
    "resnet2d-lstm": (30.5, 108.0, 0.9862), "clstm-resnet2d": (22.8, 81.8, 0.9893),
    "resnet3d-s": (16.2, 58.0, 0.9955), "resnet3d-s-w": (15.2, 54.7, 0.9959),
    "resnet3d-s-d": (14.9, 53.7, 0.9959), "resnet2d-s": (30.7, 110.0, 0.9838),
    "resnet2d-s-w": (15.2, 54.7, 0.9959), "resnet2d-s-d": (14.9, 53.7, 0.9959),
}  # fmt: skip
PAPER: dict[str, dict[str, float]] = {
    m: {"mae_mN": a, "rel_mae": r * 1e-3, "pearson_r": p} for m, (a, r, p) in _PAPER_A.items()
}


def paper_class(model: str) -> str:
    from inference.models import INPUTS

    return "4D" if model in FOUR_D else CLASS_OF_INPUT[INPUTS[model]]


def load_runs(out: Path) -> list[dict]:
    """Every finished run under out/runs, with its predictions."""
    runs = []
    for d in sorted((Path(out) / RUNS).iterdir()):
        if not (d / METRICS).is_file() or not (d / PREDICTIONS).is_file():
            continue
        m = json.loads((d / METRICS).read_text())
        with np.load(d / PREDICTIONS) as z:
            m["pred"] = {k: z[k] for k in z.files}
        runs.append(m)
    return runs


def pooled_frames(runs: list[dict], model: str) -> dict[tuple[str, int], tuple[float, float]]:
    """(experiment, frame) -> (target, prediction averaged over the seeds) of one model."""
    acc: dict[tuple[str, int], list] = {}
    for r in runs:
        if r["model"] != model:
            continue
        p = r["pred"]
        for e, fr, y, yh in zip(p["experiment"], p["frame"], p["y"], p["yhat"], strict=True):
            acc.setdefault((str(e), int(fr)), [float(y), []])[1].append(float(yh))
    return {k: (y, float(np.mean(v))) for k, (y, v) in acc.items()}


def build(out: Path, models: list[str] | None = None, label_check: dict | None = None) -> dict:
    """The report as a dict (written by write())."""
    from inference.evaluate import metrics, wilcoxon

    runs = load_runs(out)
    if models is None:
        models = list(dict.fromkeys(r["model"] for r in runs))
    rep: dict = {"models": {}, "wilcoxon": [], "bias": {}, "runs": [], "label_check": label_check}
    frames = {}
    for m in models:
        mine = [r for r in runs if r["model"] == m]
        if not mine:
            continue
        vals = {k: np.array([r["metrics"][k] for r in mine], float) for k in METRIC_KEYS}
        pf = pooled_frames(runs, m)
        frames[m] = pf
        y = np.array([v[0] for v in pf.values()])
        yh = np.array([v[1] for v in pf.values()])
        rep["models"][m] = {
            "class": paper_class(m), "runs": len(mine),
            "folds": sorted({r["fold"] for r in mine}), "seeds": sorted({r["seed"] for r in mine}),
            **{k: {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0}
               for k, v in vals.items()},
            "pooled": metrics(y, yh), "paper": PAPER.get(m),
        }  # fmt: skip
        for r in mine:
            for e, b in r["experiments"].items():
                rep["bias"].setdefault(e, {}).setdefault(m, []).append(b["bias_mN"])
            rep["runs"].append({k: r[k] for k in ("model", "fold", "seed", "test", "steps",
                                                  "train_s")} | r["metrics"])  # fmt: skip
    for a, b in itertools.combinations(list(frames), 2):
        common = sorted(set(frames[a]) & set(frames[b]))
        if len(common) < 2:
            continue
        ea = np.array([abs(frames[a][k][1] - frames[a][k][0]) for k in common])
        eb = np.array([abs(frames[b][k][1] - frames[b][k][0]) for k in common])
        w = wilcoxon(ea, eb) if np.any(ea != eb) else {"statistic": float("nan"),
                                                        "p_value": 1.0, "n": len(common)}  # fmt: skip
        rep["wilcoxon"].append({"a": a, "b": b, **w, "mae_a_mN": float(ea.mean() * MN),
                                "mae_b_mN": float(eb.mean() * MN)})  # fmt: skip
    rep["bias"] = {e: {m: {"mean": float(np.mean(v)), "sd": float(np.std(v)), "runs": len(v)}
                       for m, v in row.items()} for e, row in sorted(rep["bias"].items())}  # fmt: skip
    rep["_frames"] = frames
    return rep


def _pm(d: dict, fmt: str, runs: int = 2) -> str:
    """mean ± sd (the sd only where there are two runs or more)."""
    return f"{d['mean']:{fmt}} ± {d['sd']:{fmt}}" if runs > 1 else f"{d['mean']:{fmt}}"


def to_markdown(rep: dict, title: str = "Study") -> str:
    lines = [f"# {title}", "", "Metrics over the held-out folds: mean ± sd over runs "
             "(folds x seeds); *pooled*: all held-out frames at once (predictions averaged over "
             "seeds). Paper: Gessert et al. (MedIA 2020), its phantom dataset A (real OCT, not this "
             "mock world: a scale to read against, not a target).", "",
             "| model | class | runs | MAE (mN) | rel. MAE | Pearson r | R² | pooled MAE (mN) | "
             "pooled r | paper MAE / rMAE / PCC |", "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for m, s in rep["models"].items():
        paper = s["paper"]
        ptxt = (f"{paper['mae_mN']} / {paper['rel_mae']:.3f} / {paper['pearson_r']}" if paper
                else "")  # fmt: skip
        n = s["runs"]
        lines.append(f"| {m} | {s['class']} | {n} | {_pm(s['mae_mN'], '.2f', n)} | "
                     f"{_pm(s['rel_mae'], '.3f', n)} | {_pm(s['pearson_r'], '.4f', n)} | "
                     f"{_pm(s['r2'], '.3f', n)} | {s['pooled']['mae_mN']:.2f} | "
                     f"{s['pooled']['pearson_r']:.4f} | {ptxt} |")  # fmt: skip
    if rep["wilcoxon"]:
        lines += ["", "## Paired Wilcoxon signed-rank tests (absolute errors, held-out frames)",
                  "", "| model A | model B | frames | MAE A (mN) | MAE B (mN) | statistic | p |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for w in rep["wilcoxon"]:
            lines.append(f"| {w['a']} | {w['b']} | {w['n']} | {w['mae_a_mN']:.2f} | "
                         f"{w['mae_b_mN']:.2f} | {w['statistic']:.1f} | {w['p_value']:.3g} |")  # fmt: skip
    models = list(rep["models"])
    if rep["bias"]:
        lines += ["", "## Mean residual (prediction − label) per held-out experiment, mN",
                  "", "(mean over seeds; ± the sd over seeds when there are several)", "",
                  "| experiment | " + " | ".join(models) + " |",
                  "|---|" + "---|" * len(models)]  # fmt: skip
        for e, row in rep["bias"].items():
            cells = []
            for m in models:
                b = row.get(m)
                cells.append("" if b is None else f"{b['mean']:+.2f}" +
                             (f" ± {b['sd']:.2f}" if b["runs"] > 1 else ""))  # fmt: skip
            lines.append(f"| {e} | " + " | ".join(cells) + " |")
    if rep.get("figures"):
        lines += ["", "## Figures", ""] + [f"![{Path(p).stem}]({p})" for p in rep["figures"]]
    return "\n".join(lines) + "\n"


def figures(rep: dict, folder: Path) -> list[str]:
    """Regression per model, error against force, bias per experiment (PNG, relative paths)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from inference.evaluate import regression_plot

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    frames = rep["_frames"]
    for i, (m, pf) in enumerate(frames.items()):
        y = np.array([v[0] for v in pf.values()])
        yh = np.array([v[1] for v in pf.values()])
        paths.append(regression_plot(y, yh, folder, m, i))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for m, pf in frames.items():
        y = np.array([v[0] for v in pf.values()]) * MN
        r = np.array([v[1] - v[0] for v in pf.values()]) * MN
        edges = np.linspace(y.min(), y.max(), 13)
        idx = np.clip(np.digitize(y, edges) - 1, 0, len(edges) - 2)
        mid = (edges[:-1] + edges[1:]) / 2
        has = np.array([np.any(idx == j) for j in range(len(mid))])
        mae = np.array([np.abs(r[idx == j]).mean() if h else np.nan for j, h in enumerate(has)])
        bias = np.array([r[idx == j].mean() if h else np.nan for j, h in enumerate(has)])
        ax.plot(mid, mae, "o-", label=m)
        bx.plot(mid, bias, "o-", label=m)
    ax.set(xlabel="label force (mN)", ylabel="mean |error| (mN)", title="error against force")
    bx.axhline(0, color="k", lw=0.8)
    bx.set(xlabel="label force (mN)", ylabel="mean residual (mN)", title="bias against force")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(folder / "error-vs-force.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    if rep["bias"]:
        exps, models = list(rep["bias"]), list(rep["models"])
        fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(exps) * max(1, len(models)) / 2), 4))
        width = 0.8 / max(1, len(models))
        for j, m in enumerate(models):
            v = [rep["bias"][e].get(m, {}).get("mean", np.nan) for e in exps]
            ax.bar(np.arange(len(exps)) + j * width, v, width, label=m)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(np.arange(len(exps)) + 0.4 - width / 2, exps, rotation=45, ha="right")
        ax.set(ylabel="mean residual (mN)", title="bias per held-out experiment")
        ax.legend(fontsize=8)
        fig.tight_layout()
        paths.append(folder / "bias-per-experiment.png")
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
    return [str(Path(p).relative_to(folder.parent)) for p in paths]


def write(out: Path, models: list[str] | None = None, label_check: dict | None = None,
          plots: bool = True, title: str = "Study") -> dict:  # fmt: skip
    """Build the report and write study.md, study.json (and figures/); returns the report."""
    out = Path(out)
    rep = build(out, models, label_check)
    if plots and rep["_frames"]:
        rep["figures"] = figures(rep, out / "figures")
    frames = rep.pop("_frames")
    rep["frames"] = {m: len(v) for m, v in frames.items()}
    for name, text in (("study.md", to_markdown(rep, title)),
                       ("study.json", json.dumps(rep, indent=2, default=float))):  # fmt: skip
        tmp = out / f".{name}.{os.getpid()}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out / name)
    return rep

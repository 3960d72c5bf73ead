"""How much of a held-out experiment's offset any model with a p-frame window must make on the
mock's world, from the truth file alone (no training).

The mock's material is quasi-linear viscoelastic (mocks.world): F = k (g_inf h + sum q_i) + p,
each Maxwell branch q_i' = g_i h' - q_i / tau_i. The phantom's slow branch (tau 3 s, 10 % of the
stiffness) remembers seconds of indentation history that a window of p = 6 frames (0.1 s at
60 Hz) does not show. Three linear oracles on the TRUE indentation at each frame, each fitted
on all experiments but one and scored on that one (leave one experiment out, as a fold):

- `window`: h(d) at the window's p frames (what a perfect image model of that window knows);
- `window+fast`: plus the fast branch's state q_1 (tau 0.2 s);
- `window+slow`: plus both branch states (the force's whole memory).

The held-out mean residual per experiment of each oracle is the offset that window alone
cannot avoid. Uses mocks.world.MATERIALS (the world's own parameters) to form h and q.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

MN = 1e3


def branch_states(t_ns: np.ndarray, h: np.ndarray, g, tau) -> np.ndarray:
    """(N, len(g)) Maxwell branch states along a 1 kHz series, as the world integrates them."""
    dt = np.diff(t_ns.astype(np.float64)) * 1e-9
    dh = np.diff(h)
    q = np.zeros((len(h), len(g)))
    if len(dt) and np.all(dt > 0) and np.ptp(dt) < 1e-9 * 1e-3:  # the world's uniform grid
        from scipy.signal import lfilter

        for i, (gi, ti) in enumerate(zip(g, tau, strict=True)):
            e = np.exp(-dt[0] / ti)
            q[1:, i] = lfilter([gi * (ti / dt[0]) * (1.0 - e)], [1.0, -e], dh)
        return q
    state = np.zeros(len(g))
    for n in range(1, len(h)):
        if dt[n - 1] > 0:
            for i, (gi, ti) in enumerate(zip(g, tau, strict=True)):
                e = np.exp(-dt[n - 1] / ti)
                state[i] = state[i] * e + gi * dh[n - 1] * (ti / dt[n - 1]) * (1.0 - e)
        q[n] = state
    return q


def window_features(hf, df, tm, ends, p) -> np.ndarray:
    """What p frames show of the force: h and d at each frame, the newest rate and its
    products with h (the damping term) and with itself (friction grows with speed)."""
    cols = [hf[ends - k] for k in range(p)] + [df[ends - k] for k in range(p)]
    if p > 1:
        rate = (df[ends] - df[ends - 1]) / np.maximum((tm[ends] - tm[ends - 1]) * 1e-9, 1e-6)
        cols += [rate, hf[ends] * rate, rate * np.abs(rate), hf[ends] * np.abs(rate)]
    return np.stack(cols, 1)


def oracle_offsets(files: Sequence[str | Path], truth_path: str | Path, p: int = 6,
                   material: str = "phantom") -> dict:  # fmt: skip
    """Per experiment: the held-out mean residual (mN) and MAE of the three oracles."""
    from mocks.truth import open_truth
    from mocks.world import MATERIALS
    from recorder import open_experiment

    m = MATERIALS[material]
    if len(files) < 2:
        return {"p": p, "material": material, "rows": [], "note": "needs 2 experiments or more"}
    tr = open_truth(truth_path)
    tt, d = tr["tip/t_ns"], np.maximum(tr["tip/indentation"], 0.0)
    h = np.where(d > 0, d**m.n, 0.0)
    if np.isfinite(m.layer_depth_mm):
        h = h + m.layer_gain * np.maximum(0.0, d - m.layer_depth_mm) ** 2
    q = branch_states(tt, h, m.g, m.tau_s)
    force = np.linalg.norm(tr["tip/force"], axis=1)
    per = []
    for path in files:
        with open_experiment(path) as e:
            fi = e["oct/frame_index"]
        idx = np.clip(np.searchsorted(tr["oct/frame_index"], fi), 0, len(tr["oct/frame_index"]) - 1)
        tm = tr["oct/t_mid_ns"][idx].astype(np.float64)
        hf = np.interp(tm, tt.astype(np.float64), h)
        df = np.interp(tm, tt.astype(np.float64), d)
        qf = np.stack([np.interp(tm, tt.astype(np.float64), q[:, i]) for i in range(q.shape[1])], 1)
        ff = np.interp(tm, tt.astype(np.float64), force)
        ends = np.arange(p - 1, len(hf))
        win = window_features(hf, df, tm, ends, p)
        per.append({"experiment": Path(path).stem, "y": ff[ends],
                    "window": win, "fast": qf[ends, :1], "slow": qf[ends]})  # fmt: skip
    feats = {"window": lambda r: r["window"],
             "window+fast": lambda r: np.hstack([r["window"], r["fast"]]),
             "window+slow": lambda r: np.hstack([r["window"], r["slow"]])}  # fmt: skip
    rows = []
    for k, held in enumerate(per):
        row = {"experiment": held["experiment"], "true_mean_mN": float(held["y"].mean() * MN)}
        for name, fx in feats.items():
            rest = [r for j, r in enumerate(per) if j != k]
            x = np.vstack([fx(r) for r in rest])
            x = np.hstack([x, np.ones((len(x), 1))])
            y = np.concatenate([r["y"] for r in rest])
            coef, *_ = np.linalg.lstsq(x, y, rcond=None)
            xh = np.hstack([fx(held), np.ones((len(held["y"]), 1))])
            res = xh @ coef - held["y"]
            row[name] = {
                "bias_mN": float(res.mean() * MN),
                "mae_mN": float(np.abs(res).mean() * MN),
            }
        rows.append(row)
    return {"p": p, "material": material, "rows": rows}


def to_markdown(oc: dict) -> str:
    names = ["window", "window+fast", "window+slow"]
    if not oc["rows"]:
        return f"(window oracles: {oc.get('note', 'no experiments')})\n"
    lines = [f"## Offsets a {oc['p']}-frame window cannot avoid (truth-only oracles, "
             f"{oc['material']})", "",
             "Held-out mean residual (MAE) in mN of linear oracles on the true indentation, "
             "each fitted on the other experiments.", "",
             "| experiment | mean force (mN) | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]  # fmt: skip
    for r in oc["rows"]:
        cells = [f"{r[n]['bias_mN']:+.2f} ({r[n]['mae_mN']:.2f})" for n in names]
        lines.append(f"| {r['experiment']} | {r['true_mean_mN']:.1f} | " + " | ".join(cells) + " |")
    for n in names:
        b = np.array([r[n]["bias_mN"] for r in oc["rows"]])
        lines.append(
            f"\n`{n}`: |bias| mean {np.abs(b).mean():.2f} mN, max {np.abs(b).max():.2f} mN"
        )
    return "\n".join(lines) + "\n"


def figure(oc: dict, bias: dict, plans: dict, path: Path) -> Path:
    """Per held-out experiment: the models' bias beside the window oracles' (left), and the
    models' bias against the tool tilt and the ROI offset of the experiment (middle, right).
    `bias`: report["bias"] ({experiment: {model: {"mean": mN}}}); `plans`: {experiment: plan}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exps = [r["experiment"] for r in oc["rows"]] or sorted(bias)
    models = sorted({m for row in bias.values() for m in row})
    series = {f"oracle {n}": [r[n]["bias_mN"] for r in oc["rows"]]
              for n in ("window", "window+slow")} if oc["rows"] else {}  # fmt: skip
    for m in models:
        series[m] = [bias.get(e, {}).get(m, {}).get("mean", np.nan) for e in exps]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    width = 0.8 / max(1, len(series))
    for j, (name, v) in enumerate(series.items()):
        axes[0].bar(np.arange(len(exps)) + j * width, v, width, label=name)
    axes[0].set_xticks(np.arange(len(exps)) + 0.4 - width / 2, exps, rotation=45, ha="right")
    axes[0].set(ylabel="mean residual (mN)", title="bias per held-out experiment")
    axes[0].legend(fontsize=7)
    for ax, key, label in ((axes[1], "tilt", "tool tilt |(U, V)| (deg)"),
                           (axes[2], "roi", "|ROI offset| (mm)")):  # fmt: skip
        for m in models:
            xs, ys = [], []
            for e in exps:
                p = plans.get(e) or {}
                if not p or m not in bias.get(e, {}):
                    continue
                x = np.hypot(*p["orientation_deg"][:2]) if key == "tilt" else np.hypot(
                    *p["roi_offset_mm"])  # fmt: skip
                xs.append(x)
                ys.append(bias[e][m]["mean"])
            ax.scatter(xs, ys, label=m)
        ax.axhline(0, color="k", lw=0.8)
        ax.set(xlabel=label, ylabel="model bias (mN)", title=f"bias against {key}")
    axes[1].legend(fontsize=7)
    for ax in axes:
        ax.axhline(0, color="k", lw=0.8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def sweep(files: Sequence[str | Path], truth_path: str | Path, ps=(1, 6, 30, 180)) -> dict:
    """The window oracles for several window lengths p (frames): what longer context buys."""
    out = {}
    for p in ps:
        rows = oracle_offsets(files, truth_path, p)["rows"]
        if not rows:
            continue
        out[p] = {n: {"mean_abs_bias_mN": float(np.mean([abs(r[n]["bias_mN"]) for r in rows])),
                      "max_abs_bias_mN": float(np.max([abs(r[n]["bias_mN"]) for r in rows])),
                      "mae_mN": float(np.mean([r[n]["mae_mN"] for r in rows]))}
                  for n in ("window", "window+slow")}  # fmt: skip
    return out


def sweep_markdown(sw: dict) -> str:
    lines = ["## What a longer window buys (held-out, truth-only linear oracles)", "",
             "| p (frames) | window: mean / max abs bias (mN) | window: MAE (mN) | "
             "window+slow: mean / max abs bias | window+slow: MAE |", "|---|---|---|---|---|"]  # fmt: skip
    for p, r in sw.items():
        w, s = r["window"], r["window+slow"]
        lines.append(f"| {p} | {w['mean_abs_bias_mN']:.2f} / {w['max_abs_bias_mN']:.2f} | "
                     f"{w['mae_mN']:.2f} | {s['mean_abs_bias_mN']:.2f} / "
                     f"{s['max_abs_bias_mN']:.2f} | {s['mae_mN']:.2f} |")  # fmt: skip
    return "\n".join(lines) + "\n"

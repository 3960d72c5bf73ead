"""The labels of recorded mock experiments against the mock's truth file, per experiment.

A model trained on labels with an offset per experiment learns the offset as noise and shows it
on a held-out experiment as a bias; this check tells such a label defect from a model that does
not generalise. Per experiment: the label (|tip force| of each volume) against the true |tip
force| at the volume's true mid-acquisition time, the recorded tip-frame force vector against the
true one at each wrench sample's true send time, the mean error in contact and out of it, its
drift over the experiment, beside the experiment's orientation and ROI offset (its plan).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

MN = 1e3
CONTACT_N = 0.02  # true |tip force| above which a frame counts as in contact


def _interp_rows(t: np.ndarray, tt: np.ndarray, rows: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, tt, rows[:, k]) for k in range(rows.shape[1])], axis=1)


def check_experiment(path: str | Path, truth) -> dict:
    """One experiment file against the truth (`mocks.truth.open_truth`)."""
    from recorder import open_experiment

    with open_experiment(path) as e:
        plan = e.trajectory.get("plan", {})
        fi, label, valid = e["oct/frame_index"], e["label/force"], e["label/valid"]
        n = min(len(fi), len(label))
        fi, label, valid = fi[:n], label[:n].astype(float), valid[:n]
        seq, tip = e["force/ft_sequence"], e["force/tip"].astype(float)
    tt = truth["tip/t_ns"].astype(float)
    idx = np.searchsorted(truth["oct/frame_index"], fi)
    ok = (idx < len(truth["oct/frame_index"])) & valid
    idx = np.clip(idx, 0, len(truth["oct/frame_index"]) - 1)
    ok &= truth["oct/frame_index"][idx] == fi
    t_mid = truth["oct/t_mid_ns"][idx].astype(float)
    true = np.linalg.norm(_interp_rows(t_mid, tt, truth["tip/force"]), axis=1)
    err = (label - true)[ok]
    contact = true[ok] > CONTACT_N
    verr, ts = np.zeros((0, 3)), np.zeros(0)
    nseq = len(truth["netft/ft_sequence"])
    if len(seq) and nseq:  # the tip-frame vector at each wrench sample's true send time
        j = np.clip(np.searchsorted(truth["netft/ft_sequence"], seq), 0, nseq - 1)
        okw = truth["netft/ft_sequence"][j] == seq
        t_w = truth["netft/t_send_ns"][j].astype(float)[okw]
        verr = tip[okw] - _interp_rows(t_w, tt, truth["tip/force"])
        ts = (t_w - t_w[0]) / 1e9 if len(t_w) else ts
    slope = np.polyfit(ts, verr, 1)[0] * MN if len(ts) > 2 else np.full(3, np.nan)
    t_frames = (t_mid[ok] - t_mid[ok][0]) / 1e9 if ok.any() else np.zeros(0)
    return {
        "experiment": Path(path).stem, "frames": int(ok.sum()), "contact_frames": int(contact.sum()),
        "label_bias_mN": float(err.mean() * MN) if len(err) else float("nan"),
        "label_mae_mN": float(np.abs(err).mean() * MN) if len(err) else float("nan"),
        "label_bias_contact_mN": float(err[contact].mean() * MN) if contact.any() else float("nan"),
        "label_bias_free_mN": float(err[~contact].mean() * MN) if (~contact).any() else float("nan"),
        "tip_bias_mN": (verr.mean(axis=0) * MN).tolist() if len(verr) else [float("nan")] * 3,
        "tip_drift_mN_per_s": np.asarray(slope).tolist(),
        "true_mean_mN": float(true[ok].mean() * MN) if ok.any() else float("nan"),
        "orientation_deg": plan.get("orientation_deg"), "roi_offset_mm": plan.get("roi_offset_mm"),
        "depth_mm": plan.get("depth_mm"),
        "_series": {"t_s": t_frames, "label": label[ok], "true": true[ok]},
    }  # fmt: skip


def label_check(files: Sequence[str | Path], truth_path: str | Path) -> dict:
    """Every experiment file against one truth file; the rows and their correlations."""
    from mocks.truth import open_truth

    truth = open_truth(truth_path)
    rows = [check_experiment(p, truth) for p in files]
    bias = np.array([r["label_bias_mN"] for r in rows])
    corr = {}
    feats = {
        "U": [r["orientation_deg"][0] for r in rows], "V": [r["orientation_deg"][1] for r in rows],
        "W": [r["orientation_deg"][2] for r in rows],
        "tilt": [float(np.hypot(*r["orientation_deg"][:2])) for r in rows],
        "roi_x": [r["roi_offset_mm"][0] for r in rows], "roi_y": [r["roi_offset_mm"][1] for r in rows],
        "index": list(range(len(rows))),
    }  # fmt: skip
    if len(rows) > 2 and np.std(bias) > 0:
        for k, v in feats.items():
            v = np.asarray(v, float)
            corr[k] = float(np.corrcoef(v, bias)[0, 1]) if np.std(v) > 0 else float("nan")
    return {"truth": str(truth_path), "rows": rows, "corr_bias_with": corr}


def to_markdown(lc: dict) -> str:
    lines = ["## Labels against the truth file", "",
             f"Truth: `{lc['truth']}`. Label error = label − true |tip force| at the true "
             f"mid-acquisition time (in contact: true force > {CONTACT_N * MN:.0f} mN); tip error "
             "= recorded − true tip-frame force at each wrench sample.", "",
             "| experiment | frames | label bias (mN) | in contact | out of contact | label MAE "
             "| tip error x y z (mN) | drift z (mN/s) | UVW (deg) | ROI (mm) |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in lc["rows"]:
        uvw = ", ".join(f"{a:+.1f}" for a in r["orientation_deg"] or [])
        roi = ", ".join(f"{a:+.2f}" for a in r["roi_offset_mm"] or [])
        tb = " ".join(f"{a:+.2f}" for a in r["tip_bias_mN"])
        lines.append(f"| {r['experiment']} | {r['frames']} | {r['label_bias_mN']:+.2f} | "
                     f"{r['label_bias_contact_mN']:+.2f} | {r['label_bias_free_mN']:+.2f} | "
                     f"{r['label_mae_mN']:.2f} | {tb} | {r['tip_drift_mN_per_s'][2]:+.3f} | "
                     f"{uvw} | {roi} |")  # fmt: skip
    if lc["corr_bias_with"]:
        c = ", ".join(f"{k} {v:+.2f}" for k, v in lc["corr_bias_with"].items())
        lines += ["", f"Correlation of the label bias with: {c}"]
    return "\n".join(lines) + "\n"


def figure(lc: dict, path: Path) -> Path:
    """Label bias per experiment against tilt and ROI offset; label against truth over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = lc["rows"]
    bias = [r["label_bias_mN"] for r in rows]
    tilt = [float(np.hypot(*r["orientation_deg"][:2])) for r in rows]
    roi = [float(np.hypot(*r["roi_offset_mm"])) for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].scatter(tilt, bias)
    axes[0].set(xlabel="tool tilt |(U, V)| (deg)", ylabel="label bias (mN)", title="bias vs tilt")
    axes[1].scatter(roi, bias)
    axes[1].set(xlabel="|ROI offset| (mm)", ylabel="label bias (mN)", title="bias vs ROI offset")
    for ax in axes[:2]:
        ax.axhline(0, color="k", lw=0.8)
        for r, x, b in zip(rows, tilt if ax is axes[0] else roi, bias, strict=True):
            ax.annotate(r["experiment"][-3:], (x, b), fontsize=7)
    s = rows[0]["_series"]
    axes[2].plot(s["t_s"], s["true"] * MN, label="truth |tip force|")
    axes[2].plot(s["t_s"], s["label"] * MN, lw=0.8, label="label")
    axes[2].set(xlabel="t (s)", ylabel="force (mN)", title=f"{rows[0]['experiment']}")
    axes[2].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def public(lc: dict) -> dict:
    """The check without its per-frame series (for JSON)."""
    return {**lc, "rows": [{k: v for k, v in r.items() if k != "_series"} for r in lc["rows"]]}

"""What the model's images show per experiment, against the truth: the dip of the depth map
(the model's own input, `inference.data.load_experiment(..., "depth")`) against the true
indentation, and where in the field of view the dip sits.

An image-side cause of a per-experiment offset would show as a dip depth that reads the same
indentation differently from one experiment to the next (its offset from one line fitted over
all experiments, in µm of indentation), or as a dip the model has seen nowhere else (position).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def image_check(files: Sequence[str | Path], truth_path: str | Path, cache_dir=None) -> dict:
    """Per experiment: the dip-depth offset (µm of indentation) and the dip's mean position."""
    from inference.data import load_experiment
    from mocks.truth import open_truth
    from recorder import open_experiment

    tr = open_truth(truth_path)
    tt = tr["tip/t_ns"].astype(np.float64)
    per = []
    for path in files:
        ex = load_experiment(Path(path), "depth", cache_dir=cache_dir)
        with open_experiment(path) as e:
            fi = e["oct/frame_index"][: len(ex.frames)]
        idx = np.clip(np.searchsorted(tr["oct/frame_index"], fi), 0, len(tr["oct/frame_index"]) - 1)
        d = np.interp(tr["oct/t_mid_ns"][idx].astype(np.float64), tt, tr["tip/indentation"])
        flat = ex.frames.reshape(len(ex.frames), -1)
        peak = np.argmax(flat, axis=1)
        w = ex.frames.shape[-1]
        per.append({"experiment": Path(path).stem, "d": d, "dip": flat.max(axis=1),
                    "x": peak // w, "y": peak % w, "rest": float(np.median(flat))})  # fmt: skip
    d_all = np.concatenate([r["d"] for r in per])
    dip_all = np.concatenate([r["dip"] for r in per])
    slope, icpt = np.polyfit(d_all, dip_all, 1)
    rows = []
    for r in per:
        res_um = (r["dip"] - (slope * r["d"] + icpt)) / slope * 1e3
        rows.append({"experiment": r["experiment"], "dip_offset_um": float(res_um.mean()),
                     "dip_rms_um": float(np.sqrt(np.mean(res_um**2))),
                     "dip_x_px": float(r["x"].mean()), "dip_y_px": float(r["y"].mean()),
                     "rest_level": r["rest"]})  # fmt: skip
    return {"slope_per_mm": float(slope), "intercept": float(icpt), "rows": rows}


def to_markdown(ic: dict) -> str:
    lines = ["## The images against the truth (depth maps, the 2D models' input)", "",
             f"Dip depth = max of the depth map, fitted over all experiments as "
             f"{ic['slope_per_mm']:.4f} x indentation (mm) + {ic['intercept']:.4f}; per "
             "experiment its mean offset from that line in µm of indentation, and the dip's mean "
             "position in the 32 x 32 map.", "",
             "| experiment | dip offset (µm) | rms (µm) | dip x (px) | dip y (px) |",
             "|---|---|---|---|---|"]  # fmt: skip
    for r in ic["rows"]:
        lines.append(f"| {r['experiment']} | {r['dip_offset_um']:+.2f} | {r['dip_rms_um']:.2f} | "
                     f"{r['dip_x_px']:.1f} | {r['dip_y_px']:.1f} |")  # fmt: skip
    return "\n".join(lines) + "\n"

"""`rig plot FILE -o out.png`: one figure of an experiment.

Panels: tip force against time with each volume's label on it (invalid labels marked), commanded
against measured motion along the needle, a B-scan through the middle of the volume at peak
force (the volume with the largest valid label), and that volume's depth map (index of the maximum along depth).

A file that cannot be plotted (missing, a folder, not an experiment file, truncated) gets one
line on stderr naming it and what is wrong, and exit status 3.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an experiment file (exp-NNN.h5)")
    parser.add_argument("-o", "--out", type=Path, help="PNG to write (default: FILE with .png)")


def _needle_depth(poses: np.ndarray, ref: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Travel along the needle (mm) from the reference pose."""
    return (poses[:, :3] - ref[:3]) @ axis


def plot_experiment(path: Path, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from recorder import open_experiment

    with open_experiment(path) as e:
        wt, tip = e["force/t_ns"], e["force/tip"]
        vt, lab, valid = e["oct/t_ns"], e["label/force"], e["label/valid"]
        ht, pose, target = e["hexapod/t_ns"], e["hexapod/pose"], e["hexapod/target"]
        traj = e.trajectory
        status = e.status
        n_lab = min(len(vt), len(lab))
        t0 = int(min([x[0] for x in (wt, vt, ht) if len(x)], default=0))
        mag = np.linalg.norm(tip, axis=1) if len(tip) else np.zeros(0)
        peak_vol = None
        if n_lab and valid[:n_lab].any():
            lv = np.where(valid[:n_lab], lab[:n_lab], -np.inf)
            peak_vol = int(np.argmax(lv))
        elif e.n_volumes:
            peak_vol = e.n_volumes - 1
        vol = e.volume(peak_vol) if peak_vol is not None else None
        stops = [(t, k, d) for t, k, d in e.events if k == "stop"]

    fig = plt.figure(figsize=(13, 8.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 3)
    ax_f = fig.add_subplot(gs[0, :])
    ax_m = fig.add_subplot(gs[1, 0])
    ax_b = fig.add_subplot(gs[1, 1])
    ax_d = fig.add_subplot(gs[1, 2])
    fig.suptitle(f"{path.name}: {traj.get('kind', '?')} — status: {status}")

    ts = (wt - t0) / 1e9
    ax_f.plot(ts, mag, lw=0.7, color="0.4", label="|F tip| (wrench, 500 Hz)")
    tv = (vt[:n_lab] - t0) / 1e9
    ok = valid[:n_lab]
    ax_f.plot(tv[ok], lab[:n_lab][ok], ".", ms=3, color="tab:blue", label="volume labels")
    if (~ok).any():
        ax_f.plot(tv[~ok], np.zeros((~ok).sum()), "x", ms=4, color="tab:red", label="invalid")
    for t, _k, d in stops:
        ax_f.axvline((t - t0) / 1e9, color="tab:red", ls="--", lw=1)
        ax_f.text((t - t0) / 1e9, ax_f.get_ylim()[1] * 0.9, " stop: " + d.split(":")[0],
                  color="tab:red", fontsize=8)  # fmt: skip
    if peak_vol is not None and peak_vol < n_lab:
        ax_f.axvline(tv[peak_vol], color="tab:green", lw=0.8, ls=":")
    ax_f.set_xlabel("time (s)")
    ax_f.set_ylabel("tip force (N)")
    ax_f.legend(loc="upper right", fontsize=8)

    if len(pose):
        axis = np.asarray(traj.get("needle_axis", (0.0, 0.0, -1.0)), float)
        ref = np.asarray(traj.get("start", pose[0]), float)
        th = (ht - t0) / 1e9
        ax_m.plot(th, _needle_depth(target, ref, axis), lw=1, label="commanded")
        ax_m.plot(th, _needle_depth(pose, ref, axis), lw=1, ls="--", label="measured")
        ax_m.legend(fontsize=8)
    ax_m.set_xlabel("time (s)")
    ax_m.set_ylabel("depth past contact along needle (mm)")
    ax_m.set_title("motion")

    if vol is not None:
        x = vol.shape[0] // 2
        ax_b.imshow(vol[x].T, aspect="auto", cmap="gray", origin="upper")
        ax_b.set_title(f"B-scan x={x}, volume {peak_vol} (peak force)")
        ax_b.set_xlabel("y (A-scan)")
        ax_b.set_ylabel("depth (sample)")
        depth = np.argmax(vol, axis=-1)
        im = ax_d.imshow(depth, cmap="viridis")
        fig.colorbar(im, ax=ax_d, label="depth index of max")
        ax_d.set_title("depth map")
    else:
        ax_b.text(0.5, 0.5, "no volumes", ha="center")
        ax_d.text(0.5, 0.5, "no volumes", ha="center")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run(args: argparse.Namespace) -> int:
    import sys

    from recorder import ExperimentFileError

    out = args.out or args.file.with_suffix(".png")
    if not out.suffix:
        out = out.with_suffix(".png")
    kinds = _figure_kinds()
    if out.suffix.lstrip(".").lower() not in kinds:
        from rig.cli import UsageError

        raise UsageError(
            f"--out {out}: {out.suffix!r} is not a figure format; use one of "
            + ", ".join(f".{k}" for k in sorted(kinds))
        )
    try:
        plot_experiment(args.file, out)
    except ExperimentFileError as e:  # missing, a folder, not ours, truncated: one line
        print(f"rig plot: {e}", file=sys.stderr)
        return e.exit_code
    print(f"plot: {out}")
    return 0


def _figure_kinds() -> set[str]:
    from matplotlib.backend_bases import FigureCanvasBase

    return set(FigureCanvasBase.get_supported_filetypes())

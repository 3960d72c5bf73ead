"""`rig inspect FILE`: what an experiment file holds (counts, rates, drops, labels, status, events).

Works on a finished file, a file still being written and a file left by a killed session (then
it says so, and that `rig recover FILE` makes it a plain HDF5 file again). A file that is not an
experiment file, or not whole (missing, a folder, text, another schema, truncated), gets one line
naming it and what is wrong, on stderr, and exit status 3; a truncated one with its last intact
volume. Reading never hangs (recorder.reader).

A closed file is not called by its status alone: the reader refuses one whose datasets do not match
what its recorder wrote ("inconsistent"), and inspect also runs `Experiment.verify()` (every chunk
index walked, every attribute and the first and last volume read), so a file whose data fails its
checks is reported "damaged" (exit 3), never `complete`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="an experiment file (exp-NNN.h5)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--events", type=int, default=20, help="show at most this many events")


def _rate(t_ns: np.ndarray) -> float:
    if len(t_ns) < 2:
        return 0.0
    span = (int(t_ns[-1]) - int(t_ns[0])) / 1e9
    return (len(t_ns) - 1) / span if span > 0 else 0.0


def notes(e) -> list[str]:
    """What a reader of the file should know beyond its status (how it was left)."""
    out = []
    if e.mode == "live":
        who = f" (process {', '.join(map(str, e.writer_pids))})" if e.writer_pids else ""
        out.append(f"being written now{who}: the counts grow until it closes")
    elif e.mode == "writer gone":
        out.append(
            "left open for writing by a writer that is gone (killed?): plain h5py, HDFView and "
            f"MATLAB refuse it until `rig recover {e.path}` clears the flag (shown: what it holds)"
        )
    if e.truncation is not None and e.mode == "writer gone":
        out.append(
            f"it ends at byte {e.truncation['size']} of {e.truncation['end']}: what its writer "
            "allocated past that was never written (and is not shown)"
        )
    if e.sidecar is not None:
        out.append(
            f"its writer hit a write error; the final status is in {e.path.name}.status.json "
            f"beside it (`rig recover {e.path}` puts it into the file)"
        )
    return out


def summarize(path: Path) -> dict[str, Any]:
    from recorder import open_experiment

    with open_experiment(path) as e:
        if e.mode == "closed":  # the others are cut to their intact rows when opened
            e.verify()
        vt, wt = e["oct/t_ns"], e["force/t_ns"]
        fi, rdt = e["oct/frame_index"], e["force/rdt_sequence"].astype(np.int64)
        valid = e["label/valid"]
        label = e["label/force"][valid] if len(valid) else np.zeros(0)
        tip = e["force/tip"]
        mag = np.linalg.norm(tip, axis=1) if len(tip) else np.zeros(0)
        t0 = int(min([x[0] for x in (vt, wt) if len(x)], default=0))
        t1 = int(max([x[-1] for x in (vt, wt) if len(x)], default=0))
        out = {
            "file": str(path),
            "status": e.status,
            "mode": e.mode,
            "notes": notes(e),
            "session_id": e.session_id,
            "experiment_index": e.experiment_index,
            "created_utc": e.created_utc,
            "duration_s": (t1 - t0) / 1e9,
            "volumes": e.n_volumes,
            "volume_rate_hz": _rate(vt),
            "volume_index_gaps": int(np.sum(np.diff(fi) - 1)) if len(fi) > 1 else 0,
            "wrench": e.n_wrench,
            "wrench_rate_hz": _rate(wt),
            "wrench_sequence_gaps": int(np.sum((np.diff(rdt) % (1 << 32)) - 1))
            if len(rdt) > 1
            else 0,
            "poses": e.n_poses,
            "peak_tip_force_n": float(mag.max()) if len(mag) else 0.0,
            "labels": {
                "total": int(len(valid)),
                "valid": int(valid.sum()),
                "invalid": int(len(valid) - valid.sum()),
                "min_n": float(label.min()) if len(label) else None,
                "mean_n": float(label.mean()) if len(label) else None,
                "max_n": float(label.max()) if len(label) else None,
                "std_n": float(label.std()) if len(label) else None,
            },
            "counters": e.counters,
            "calibration": e.calibration,
            "trajectory": e.trajectory,
            "events": [{"t_s": (t - t0) / 1e9, "kind": k, "detail": d} for t, k, d in e.events],
        }
    return out


def _dropped(counters: dict) -> str:
    parts = []
    for stream in ("volume", "wrench", "pose"):
        c = counters.get(stream)
        if isinstance(c, dict):
            parts.append(f"{stream} {c.get('dropped', 0)} dropped / {c.get('gaps', 0)} gaps")
    return ", ".join(parts) or "(no counters)"


def run(args: argparse.Namespace) -> int:
    import sys

    from recorder import ExperimentFileError

    try:
        s = summarize(args.file)
    except ExperimentFileError as e:
        print(f"rig inspect: {e}", file=sys.stderr)
        return e.exit_code
    if args.json:
        print(json.dumps(s, indent=2, default=str))
        return 0
    from rich.console import Console
    from rich.table import Table

    c = Console(highlight=False)
    c.print(f"[bold]{s['file']}[/]  session {s['session_id']}  experiment {s['experiment_index']}")
    c.print(f"status: [bold]{s['status']}[/]   created {s['created_utc']}")
    for note in s["notes"]:
        c.print(f"note: {note}", markup=False, soft_wrap=True)
    traj = s["trajectory"]
    c.print(f"trajectory: {traj.get('kind', '?')}  {json.dumps(traj.get('plan', {}))[:300]}")
    t = Table(show_header=True)
    for col in ("stream", "count", "rate", "gaps"):
        t.add_column(col, justify="right" if col != "stream" else "left")
    t.add_row("volumes", str(s["volumes"]), f"{s['volume_rate_hz']:.2f} Hz",
              str(s["volume_index_gaps"]))  # fmt: skip
    t.add_row("wrench", str(s["wrench"]), f"{s['wrench_rate_hz']:.1f} Hz",
              str(s["wrench_sequence_gaps"]))  # fmt: skip
    t.add_row("poses", str(s["poses"]), "", "")
    c.print(t)
    c.print(f"recorder: {_dropped(s['counters'])}")
    lb = s["labels"]
    if lb["valid"]:
        c.print(
            f"labels: {lb['valid']} valid, {lb['invalid']} invalid; |F| min {lb['min_n']:.4f} "
            f"mean {lb['mean_n']:.4f} max {lb['max_n']:.4f} std {lb['std_n']:.4f} N"
        )
    else:
        c.print(f"labels: none valid ({lb['invalid']} invalid)")
    c.print(f"peak tip force: {s['peak_tip_force_n']:.4f} N   duration {s['duration_s']:.2f} s")
    from rig.calibrate.report import calibration_lines

    for line in calibration_lines(s["calibration"]):
        c.print(line, markup=False, soft_wrap=True)
    ev = s["events"]
    c.print(f"events ({len(ev)}):")
    for e in ev[: args.events]:
        c.print(f"  {e['t_s']:9.3f} s  {e['kind']:<10} {e['detail'][:160]}", markup=False)
    if len(ev) > args.events:
        c.print(f"  ... {len(ev) - args.events} more (--events N)")
    return 0

"""`rig doctor`'s checks of what a lab set up rather than of a device: the force sensor's counts
against its full scale, the calibration fragments `rig calibrate` wrote, and an estimator
checkpoint (`--estimate`). Each adds rows to the doctor's table (rig.doctor.rows.Rows)."""

from __future__ import annotations

import math
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import Config
from rig.doctor.rows import FAIL, WARN, Rows

FRAGMENT_GLOB = "calibrate-*.toml"  # rig calibrate's default --out names
FRAGMENT_OLD_DAYS = 30.0  # older than this: the needle or the mounting may have changed since


def full_scale_rows(cal: Any, rows: Rows) -> None:
    """What one count is and what the Nano43's full scale comes to: the box's calibration must
    resolve a millinewton and fit its full scale in the records' int32 counts."""
    from drivers.ftsensor import codec
    from drivers.ftsensor.calibration import (
        FULL_SCALE_MAX_COUNTS,
        FULL_SCALE_MIN_COUNTS,
        SENSOR_RANGE,
    )

    per_n = cal.counts_per_force / codec.FORCE_TO_SI[cal.force_unit]
    per_nm = cal.counts_per_torque / codec.TORQUE_TO_SI[cal.torque_unit]
    fs_f, fs_t = SENSOR_RANGE[0] * per_n, SENSOR_RANGE[1] * per_nm
    fits = all(FULL_SCALE_MIN_COUNTS <= v <= FULL_SCALE_MAX_COUNTS for v in (fs_f, fs_t))
    rows.add("ftsensor", "full scale in counts",
             f"{SENSOR_RANGE[0]:g} N = {fs_f:.4g} counts, {SENSOR_RANGE[1]:g} N-m = {fs_t:.4g}",
             f"{FULL_SCALE_MIN_COUNTS}..{FULL_SCALE_MAX_COUNTS} (the Nano43 SI-36-0.5)", fits,
             "the box's calibration is not the Nano43's: select the sensor's own on its web page")  # fmt: skip
    step_mn = 1e3 / per_n
    rows.add("ftsensor", "force per count", f"{step_mn:.3g} mN", "<= 1 mN", step_mn <= 1.0 or WARN,
             "a coarse calibration: the labels will be quantised (check the box's setting)")  # fmt: skip


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    return a == b


def fragment_rows(cfg: Config, rows: Rows, folder: Path, now: float | None = None) -> None:
    """Each calibration fragment in `folder`: its age, and whether the loaded configuration
    holds its values (a fragment that was written but never merged calibrates nothing)."""
    now = time.time() if now is None else now
    found = sorted(Path(folder).glob(FRAGMENT_GLOB))
    if not found:
        rows.add("host", f"calibration fragments ({folder})", "none", FRAGMENT_GLOB, WARN,
                 "rig calibrate tool, surface and latency write them (or rig session --calibrate)")  # fmt: skip
        return
    for path in found:
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            rows.add("host", f"fragment {path.name}", f"unreadable: {e}", "a TOML fragment", FAIL,
                     "write it again with rig calibrate")  # fmt: skip
            continue
        days = (now - path.stat().st_mtime) / 86400.0
        keys = [
            (s, k, v) for s, sec in data.items() if isinstance(sec, dict) for k, v in sec.items()
        ]
        unmerged = [f"{s}.{k}" for s, k, v in keys if s not in cfg or not _same(cfg[s].get(k), v)]
        merged = not unmerged
        old = days > FRAGMENT_OLD_DAYS
        rows.add("host", f"fragment {path.name}",
                 f"{days:.1f} days old; " + ("merged" if merged else f"not in the config: {unmerged}"),
                 f"merged, under {FRAGMENT_OLD_DAYS:g} days old", WARN if (old or not merged) else True,
                 (f"merge it: --config rig.toml --config {path}" if not merged else "")
                 + ("; " if old and not merged else "")
                 + ("recalibrate after the needle, the tool or the phantom changed" if old else ""))  # fmt: skip


def estimator_rows(cfg: Config, rows: Rows, checkpoint: Path) -> None:
    """The checkpoint loads (bounded, weights only) and makes an estimate from volumes of the
    configured [oct] shape: what `rig session --estimate` would fail on, found before a session."""
    from inference.archive import CheckpointError, check_archive

    try:
        check_archive(checkpoint, require_pickle=True)
        from inference.runtime import StreamingEstimator

        est = StreamingEstimator.from_checkpoint(checkpoint, bf16=False)
    except (CheckpointError, OSError) as e:
        rows.add("estimator", "checkpoint loads", str(e).splitlines()[0][:200], str(checkpoint),
                 FAIL, "train it again (rig train) or name the right file")  # fmt: skip
        return
    d = est.describe()
    rows.add("estimator", "checkpoint loads", f"{d.get('model', '?')} (p {est.history}, f "
             f"{est.horizon})", str(checkpoint), True)  # fmt: skip
    shape = tuple(cfg["oct"]["shape"])
    rng = np.random.default_rng(0)
    try:
        t0 = time.perf_counter()
        for _ in range(est.history):
            est.push(rng.integers(0, 60000, size=shape, dtype=np.uint16))
        force = est.estimate()
        ms = (time.perf_counter() - t0) * 1e3
    except Exception as e:  # a model that does not fit the volumes: the message says where
        rows.add("estimator", f"fits [oct] shape {shape}", f"{type(e).__name__}: {e}"[:200],
                 "an estimate from volumes of this shape", FAIL,
                 "train on volumes of the configured shape, or set [oct] shape to what it was "
                 "trained on")  # fmt: skip
        return
    rows.add("estimator", f"fits [oct] shape {shape}",
             f"an estimate ({force:+.3f} N on noise) from {est.history} volumes in {ms:.0f} ms",
             "an estimate from volumes of this shape", math.isfinite(force),
             "the model returns a non-finite force: train it again")  # fmt: skip

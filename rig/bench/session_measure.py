"""What `rig bench session` reads back from one session: its experiment file against the mock's
truth file and the stale limits, and the estimates it heard on the estimator's endpoint.

Kept apart from the runner (rig.bench.session) so that a test can check the analysis on its own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def pct(a, q: float) -> float:
    a = np.asarray(a, dtype=np.float64)
    return float(np.percentile(a, q)) if a.size else float("nan")


def stale_limits_ms(cfg) -> dict[str, float]:
    """The watchdogs' limits: [safety] *_stale_periods times the stream's period, in ms."""
    s = cfg["safety"]
    return {
        "wrench": 1e3 * s["wrench_stale_periods"] / cfg["ftsensor"]["rate_hz"],
        "volume": 1e3 * s["volume_stale_periods"] / cfg["oct"]["rate_hz"],
    }


def gaps_ms(t_recv_ns: np.ndarray) -> np.ndarray:
    """Receive-time gaps between consecutive accepted records (ms)."""
    t = np.asarray(t_recv_ns, dtype=np.int64)
    return np.diff(t) / 1e6 if t.size > 1 else np.zeros(0)


def analyse_experiment(exp_path: Path, truth_path: Path | None, limits: dict) -> dict:
    """Counts, the largest gaps (and their distribution), the sync RMS and the recorded
    estimates of one experiment file."""
    from mocks.truth import open_truth
    from recorder import open_experiment

    out: dict = {"file": str(exp_path)}
    with open_experiment(exp_path) as e:
        out["status"] = e.status
        out["volumes"] = e.n_volumes
        out["wrench"] = e.n_wrench
        wg, vg = gaps_ms(e["force/t_recv_ns"]), gaps_ms(e["oct/t_recv_ns"])
        for name, g in (("wrench", wg), ("volume", vg)):
            out[f"{name}_gap_max_ms"] = float(g.max()) if g.size else float("nan")
            out[f"{name}_gap_p999_ms"] = pct(g, 99.9)
            out[f"{name}_gap_margin"] = (
                out[f"{name}_gap_max_ms"] / limits[name] if g.size else float("nan")
            )
        out["wrench_gaps_ms"] = wg
        frames = e["oct/frame_index"]
        fi = e["estimate/frame_index"]
        lat = e["estimate/latency_ns"] / 1e6
        in_file = np.isin(fi, frames)
        out["estimates"] = int(e.n_estimates)
        out["estimated"] = int(np.unique(fi[in_file]).size)
        out["estimate_latency_ms"] = lat[in_file]
        oct_t, frc_t, seq = e["oct/t_ns"], e["force/t_ns"], e["force/ft_sequence"]
    out["volume_sync_rms_ms"] = out["wrench_sync_rms_ms"] = float("nan")
    if truth_path is not None and Path(truth_path).exists():
        t = open_truth(truth_path)
        tf, tm = t["oct/frame_index"], t["oct/t_mid_ns"]
        j = np.searchsorted(tf, frames)
        ok = (j < len(tf)) & (tf[np.minimum(j, len(tf) - 1)] == frames)
        if ok.any():
            err = (oct_t[ok] - tm[j[ok]]).astype(np.float64)
            out["volume_sync_rms_ms"] = float(np.sqrt(np.mean(err**2))) / 1e6
        ts, tt = t["netft/ft_sequence"], t["netft/t_send_ns"]
        k = np.searchsorted(ts, seq)
        ok = (k < len(ts)) & (ts[np.minimum(k, len(ts) - 1)] == seq)
        if ok.any():
            err = (frc_t[ok] - tt[k[ok]]).astype(np.float64)
            out["wrench_sync_rms_ms"] = float(np.sqrt(np.mean(err**2))) / 1e6
    return out


def heard_estimates(got: list[tuple[dict, int]], t0_ns: int, t1_ns: int) -> dict:
    """The estimates the benchmark's own subscriber received inside [t0, t1]: latency (volume
    publish -> estimate publish, the service's header) and the compute of each estimate."""
    inside = [h for h, t in got if t0_ns <= t <= t1_ns]
    lat = np.array([h.get("latency_ns", 0) for h in inside], dtype=np.float64) / 1e6
    comp = np.array([h.get("compute_ns", 0) for h in inside], dtype=np.float64) / 1e6
    skipped = int(sum(int(h.get("skipped", 0)) for h in inside))
    return {"n": len(inside), "latency_ms": lat, "compute_ms": comp, "skipped": skipped}


def cpu_rows(usage: dict, min_share: float = 0.02) -> list[str]:
    """Markdown rows: per process its CPU (cores), then its busy threads (>= min_share)."""
    rows = []
    for role, entry in sorted((k, v) for k, v in usage.items() if not k.startswith("_")):
        threads = sorted(entry["threads"].items(), key=lambda kv: -kv[1])
        busy = ", ".join(f"{n} {100 * v:.0f} %" for n, v in threads if v >= min_share)
        rows.append(f"| {role} | {100 * entry['cpu']:.0f} % | {busy or '-'} |")
    return rows

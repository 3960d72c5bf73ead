"""`rig bench stop`: the threshold stop's latency, and the session's sync accuracy, from the truth.

The mock rig runs in its own process (`rig mock`, as for a session with --mock), the stack in
this one; both share CLOCK_MONOTONIC, so the truth file's times compare with ours.

Trip latency: the needle is held 1 mm deep in the phantom (a steady contact force), the stop
path is the session's own (ForceSensor listener -> ForceLimitMonitor with recorder.transform's
ForceChain -> StopLatch -> Hexapod.stop_now()), and its limit is armed below that force at a
random moment, so the next record is the first one over the limit. Latency = the mock's
receive time of `#24` minus the Net F/T mock's send time of that record (its `ft_sequence` is
named in the trip). It covers UDP transit, the receive thread, the check and the GCS write.

Sync accuracy: a recorded mock session (default clocks: offsets, 100 ppm drift, 1 ms jitter),
volume times against the truth's mid-acquisition times and labels against the true tip force.
"""

from __future__ import annotations

import argparse
import os
import random
import tempfile
import time
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trips", type=int, default=200, help="threshold stops to time (>= 100)")
    parser.add_argument("--session-s", type=float, default=10.0, help="sync session length")
    parser.add_argument("--seed", type=int, default=7)


def _trips(cfg, n: int, rng: random.Random) -> tuple[list[tuple[int, int]], int]:
    """n trips; returns (ft_sequence, host receive time) of each tripping record and the count
    of listener errors."""
    from drivers.ftsensor import ForceSensor
    from drivers.hexapod import Hexapod
    from recorder.transform import ForceChain
    from rig.safety import ForceLimitMonitor, StopLatch

    hx = Hexapod.from_config(cfg["hexapod"])
    hx.connect()
    sensor = ForceSensor.from_config(
        cfg["ftsensor"], stale_periods=cfg["safety"]["wrench_stale_periods"]
    )
    seqs: list[int] = []
    try:
        hx.servo(True)
        hx.reference(cfg["hexapod"]["reference_timeout_s"])
        chain = ForceChain.from_tool(cfg["tool"])
        sensor.start()
        time.sleep(0.3)
        sensor.drain()
        time.sleep(0.5)
        chain.set_tare([s.wrench for s in sensor.drain()], (0.0, 0.0, 0.0))
        latch = StopLatch(hx.stop_now)
        monitor = ForceLimitMonitor(latch, 0.1, chain)
        monitor.armed = False
        recv: dict[int, int] = {}
        sensor.add_listener(lambda smp: recv.__setitem__(smp.ft_sequence, smp.t_recv_ns))
        sensor.add_listener(monitor)
        hx.move([0, 0, cfg["mock"]["surface_z_mm"] - 1.0, 0, 0, 0])
        hx.wait_on_target(30)
        time.sleep(0.5)
        if monitor.peak_n < 0.15:
            raise RuntimeError(f"no steady contact force (peak {monitor.peak_n:.3f} N at 1 mm)")
        for _ in range(n):
            sensor.drain()
            time.sleep(rng.uniform(0.005, 0.025))
            monitor.armed = True
            if not latch.wait(2.0):
                raise RuntimeError("the armed limit did not trip within 2 s")
            monitor.armed = False
            trip = latch.tripped
            seq = int(trip.detail.split("ft_sequence ")[1].split()[0])
            seqs.append((seq, recv[seq]))
            latch.clear("rig bench stop")
            if len(recv) > 10000:
                recv.clear()
        return seqs, monitor.errors
    finally:
        sensor.close()
        hx.close()


def _latencies(truth, seqs: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(from the record's scheduled send tick, from its emission by the mock, from its arrival)
    to the next #24 at the mock, ms."""
    ft, ts = truth["netft/ft_sequence"], truth["netft/t_send_ns"]
    te = truth["netft/t_emit_ns"]
    cmd, tc = truth["hexapod/command"], truth["hexapod/t_recv_ns"]
    t24 = np.sort(tc[cmd == "#24"])
    sent, emitted, arrived = [], [], []
    for s, t_recv in seqs:
        k = np.flatnonzero(ft == s)
        if not len(k):
            continue
        t_send = ts[k[0]]
        j = np.searchsorted(t24, t_send)
        if j < len(t24):
            sent.append(t24[j] - t_send)
            emitted.append(t24[j] - te[k[0]])
            arrived.append(t24[j] - t_recv)
    ms = [np.asarray(x, float) / 1e6 for x in (sent, emitted, arrived)]
    return ms[0], ms[1], ms[2]


def _sync(cfg, out_dir: Path, duration_s: float, seed: int):
    from rig.session import Session, SessionOptions, make_plans

    cfg = cfg.replace(session={"approach_height_mm": 0.3, "approach_speed": 1.0},
                      safety={"force_limit_n": 8.0})  # fmt: skip
    plans = make_plans(cfg, SessionOptions(duration_s=duration_s, seed=seed))
    s = Session(cfg, plans, out_dir, "bench", quiet=True)
    s.run()
    return s.results[0]


def sync_metrics(exp_path: Path, truth) -> dict:
    from recorder import open_experiment

    with open_experiment(exp_path) as e:
        fi, vt = e["oct/frame_index"], e["oct/t_ns"]
        lab, ok = e["label/force"], e["label/valid"]
        fseq, ft = e["force/ft_sequence"], e["force/t_ns"]
        status, n_vol, n_wr = e.status, e.n_volumes, e.n_wrench
    idx = np.searchsorted(truth["oct/frame_index"], fi)
    t_mid = truth["oct/t_mid_ns"][idx]
    err = (vt - t_mid).astype(float) / 1e6
    tip_t, tip_f = truth["tip/t_ns"].astype(float), truth["tip/force"]
    true = np.linalg.norm(
        np.column_stack([np.interp(t_mid.astype(float), tip_t, tip_f[:, j]) for j in range(3)]),
        axis=1,
    )
    k = np.searchsorted(truth["netft/ft_sequence"], fseq)
    werr = (ft - truth["netft/t_send_ns"][k]).astype(float) / 1e6
    return {
        "status": status,
        "volumes": n_vol,
        "wrench": n_wr,
        "vol_rms_ms": float(np.sqrt(np.mean(err**2))),
        "vol_mean_ms": float(err.mean()),
        "wrench_rms_ms": float(np.sqrt(np.mean(werr**2))),
        "label_mae_mn": 1000 * float(np.mean(np.abs(lab[ok] - true[ok]))),
        "valid": f"{int(ok.sum())}/{len(ok)}",
    }


def run(args: argparse.Namespace) -> str:
    from mocks.rig import config_overrides
    from mocks.truth import open_truth
    from rig.config import load
    from rig.session import MockChild

    if args.trips < 100:
        raise SystemExit(f"rig bench stop: --trips {args.trips}: at least 100 for a p99")
    rng = random.Random(args.seed)
    load_avg = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-stop-") as tmp:
        tmp = Path(tmp)
        # the trips run on a mock without transport jitter (its emulated 0-2 ms delay would
        # otherwise be timed as stop latency); the sync session on the default, jittered one
        quiet = tmp / "no-jitter.toml"
        quiet.write_text("[mock]\njitter_ns = 0\n")
        child = MockChild(quiet, tmp / "truth-trips.h5")
        ready = child.start()
        try:
            seqs, errors = _trips(load(quiet).replace(**config_overrides(ready)), args.trips, rng)
        finally:
            child.close()
        sent, emitted, arrived = _latencies(open_truth(tmp / "truth-trips.h5"), seqs)
        child = MockChild(None, tmp / "truth-sync.h5")
        ready = child.start()
        try:
            result = _sync(load().replace(**config_overrides(ready)), tmp / "sync",
                           args.session_s, args.seed)  # fmt: skip
        finally:
            child.close()
        sync = sync_metrics(result.path, open_truth(tmp / "truth-sync.h5"))

    def row(name: str, ms: np.ndarray) -> str:
        p50, p99, mx = np.percentile(ms, [50, 99, 100])
        verdict = "within" if p99 < 2.0 else "OVER"
        return f"| {name} | {len(ms)} | {p50:.3f} | {p99:.3f} | {mx:.3f} | {verdict} |"

    lines = [
        "Threshold stop to `#24` received by the hexapod mock (truth file), measured from three "
        "points of the first wrench record over the limit: its scheduled send tick on the Net "
        "F/T mock's clock (`/netft/t_send_ns`), the moment the mock really put it on the link "
        "(`/netft/t_emit_ns`; later than the tick when the mock's own Python loop woke late, "
        "which is the mock's lateness, not the stack's), and its arrival at the stack (its host "
        "receive time). The mock rig runs in its own process without transport jitter; load "
        f"average {load_avg:.1f} at the start.",
        "",
        "| from | trips | p50 (ms) | p99 (ms) | max (ms) | budget p99 < 2 ms |",
        "|---|---:|---:|---:|---:|---|",
        row("scheduled send tick (truth t_send_ns)", sent),
        row("emission by the mock (truth t_emit_ns)", emitted),
        row("arrival (t_recv_ns)", arrived),
        "",
        f"Listener errors during the trips: {errors}.",
        "",
        f"Sync accuracy, one {args.session_s:g} s mock session (default mock clocks: offsets, "
        "±100 ppm drift, ±1 ms jitter), against the truth:",
        "",
        "| volumes | wrench | volume t RMS err (ms) | volume t mean err (ms) | wrench t RMS err "
        "(ms) | label MAE (mN) | valid labels | status |",
        "|---:|---:|---:|---:|---:|---:|---:|---|",
        f"| {sync['volumes']} | {sync['wrench']} | {sync['vol_rms_ms']:.3f} | "
        f"{sync['vol_mean_ms']:.3f} | {sync['wrench_rms_ms']:.3f} | {sync['label_mae_mn']:.2f} | "
        f"{sync['valid']} | {sync['status']} |",
    ]
    return "\n".join(lines)

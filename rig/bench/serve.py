"""`rig bench serve`: the live estimator behind the bus, as `rig serve` runs it.

A session's volumes are replayed at 60 Hz (a recorded experiment file with --data, else a sine
indentation rendered by the OCT mock, rendered before the clock starts) through
rig.bus Publisher -> rig.serve.EstimateService -> Subscriber, all on loopback in this process.
Latency is from the volume's publish (`t_pub_ns`) to the estimate's receipt here. In the same
run: the naive reference (eager fp32 forward of the whole window per volume, no reuse) through
the same path, the FLOPs of one estimate (torch's FlopCounterMode), this CPU's matmul peak
(a large matmul in the estimator's precision, measured now) and the fraction of it the
estimator reaches; and the trip latency of an estimate-based stop (estimate publish -> `#24` received by the hexapod mock).

Models are random-init unless --checkpoint is given (weights do not change the speed).
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np

MODELS = ("resnet4d", "cgru-resnet3d")  # the paper's two, measured by default
STREAM = ("cgru-resnet3d-stream",)  # its naive reference: the window form's plain forward


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model", nargs="+", choices=MODELS + STREAM, default=list(MODELS),
        help="models to measure (default: the paper's two)",
    )  # fmt: skip
    parser.add_argument("--checkpoint", help="a trained checkpoint instead of a random-init model")
    parser.add_argument("--data", help="a recorded experiment file (HDF5) to replay")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of replay")
    parser.add_argument(
        "--naive-duration", type=float, default=6.0, help="seconds of replay for the naive one"
    )
    parser.add_argument("--rate", type=float, default=60.0, help="volume rate (Hz)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--bf16", choices=("auto", "on", "off"), default="auto")
    parser.add_argument("--compile", action="store_true", help="torch.compile the estimate")
    parser.add_argument("--trips", type=int, default=50, help="estimate-based stops to time")
    parser.add_argument(
        "--hwm", type=int, default=8, help="volume queue bound at each end (SNDHWM, RCVHWM)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=max(1, (os.cpu_count() or 1) - 1),
        help="torch threads (default: all cores but one, left to ZeroMQ's I/O and the loop)",
    )


# ---------------------------------------------------------------- inputs


def sine_session(n: int = 120, rate_hz: float = 60.0, seed: int = 0) -> list[np.ndarray]:
    """n volumes of a 0.5 Hz sine indentation (0 .. 0.4 mm) rendered by the OCT mock."""
    from mocks.oct.render import Surface, render

    t = np.arange(n) / rate_hz
    depth = 0.2 * (1 - np.cos(2 * np.pi * 0.5 * t))
    return [render(Surface(indentation_mm=float(d)), seed=seed) for d in depth]


def recorded_session(path: str, n: int = 240) -> list[np.ndarray]:
    import h5py

    with h5py.File(path, "r") as f:
        vol = f["oct/volume"]
        if vol.shape[0] == 0:
            raise SystemExit(f"rig bench serve: --data {path}: /oct/volume is empty")
        return [np.ascontiguousarray(vol[i]) for i in range(min(n, vol.shape[0]))]


def peak_precision() -> str:
    """The precision the estimator multiplies in on this CPU, and so the peak to hold it to:
    bf16 where the CPU has AMX (`inference.runtime.amx_available`), fp32 elsewhere (bf16
    without hardware for it is emulated, and its peak says nothing about the estimator)."""
    from inference.runtime import amx_available

    return "bf16" if amx_available() else "fp32"


def matmul_peak_flops(seconds: float = 1.5, n: int = 2048, precision: str | None = None) -> float:
    """This CPU's matrix-multiply throughput (FLOP/s) on all its cores in `precision` (default
    `peak_precision()`): best of repeated n^3 products."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(os.cpu_count() or 1)
    try:
        return _matmul_best(n, seconds, precision or peak_precision())
    finally:
        torch.set_num_threads(threads)


def _matmul_best(n: int, seconds: float, precision: str = "bf16") -> float:
    import torch

    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    with torch.inference_mode():
        a @ b
        best = float("inf")
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


# ---------------------------------------------------------------- the replay


def replay(
    estimator, volumes: list[np.ndarray], duration_s: float, rate_hz: float, hwm: int = 8
) -> dict:
    """Volumes published at `rate_hz` for `duration_s` through the service; what came back."""
    from rig.bus import Publisher, Subscriber, connect, volume_header
    from rig.serve import EstimateService

    # both ends bounded like the service's own subscriber ([serve] rcvhwm); drops show up as gaps
    pub = Publisher("tcp://127.0.0.1:0", hwm=hwm)
    service = EstimateService(
        estimator,
        pub.endpoint,
        "tcp://127.0.0.1:0",
        status_interval_s=0,
        rcvhwm=hwm,
        log=lambda s: None,
    )
    est_sub = Subscriber(service.pub.endpoint, ["estimate"], hwm=100_000)
    published: dict[int, int] = {}  # frame_index -> t_pub_ns
    encoded0 = getattr(estimator, "encoded_total", 0)
    got: list[tuple[dict, int]] = []
    try:
        service.start()
        connect(pub, service.sub, read=False)
        connect(service.pub, est_sub)
        period_ns = int(1e9 / rate_hz)
        n = int(duration_s * rate_hz)
        done = threading.Event()

        def receive() -> None:
            while not done.is_set():
                msg = est_sub.recv(20)
                if msg is not None:
                    got.append((msg.header, time.monotonic_ns()))

        rx = threading.Thread(target=receive, name="bench-estimates", daemon=True)
        rx.start()
        t0 = time.monotonic_ns() + 50_000_000
        for k in range(n):
            due = t0 + k * period_ns
            while (wait := due - time.monotonic_ns()) > 0:
                time.sleep(wait / 1e9)
            h = pub.publish("volume", volume_header(k, due), volumes[k % len(volumes)])
            published[k] = int(h["t_pub_ns"])
        t_last = time.monotonic_ns()
        # let the last estimate (at most one compute time, plus transport) arrive
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if got and got[-1][0]["frame_index"] == n - 1:
                break
            time.sleep(0.01)
        done.set()
        rx.join()
        stats = service.stats()
    finally:
        service.close()
        est_sub.close()
        pub.close()
    if service.error is not None:
        raise RuntimeError(f"estimate service failed: {service.error!r}")
    lat = np.array([t - published[h["frame_index"]] for h, t in got], dtype=np.float64) / 1e6
    compute = np.array([h.get("compute_ns", 0) for h, _ in got], dtype=np.float64) / 1e6
    span_s = (t_last - t0) / 1e9
    warm = estimator.history - 1
    return {
        "published": n,
        "estimates": len(got),
        "rate_hz": len(got) / span_s if span_s > 0 else 0.0,
        "expected": n - warm,
        "skipped": stats["skipped"],
        "gaps": stats["gaps"] + est_sub.gaps.get("estimate", 0),
        "encoded_per_estimate": (getattr(estimator, "encoded_total", 0) - encoded0)
        / max(1, len(got)),
        "latency_ms": lat,
        "compute_ms": compute,
    }


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


# ---------------------------------------------------------------- estimate-based stop


def trip_latency(trips: int) -> np.ndarray | str:
    """Estimate publish -> `#24` at the hexapod mock, through a Subscriber feeding the session's
    EstimateMonitor (rig.safety) whose StopLatch calls Hexapod.stop_now(); in ms."""
    try:
        from drivers.hexapod import Hexapod
        from mocks.hexapod import HexapodMock
        from rig.safety import EstimateMonitor, StopLatch
    except ImportError as e:
        return f"not measured: {e}"
    from rig.bus import Publisher, Subscriber, connect, estimate_header

    mock = HexapodMock(serial=False)
    mock.start()
    hx = Hexapod(f"tcp://127.0.0.1:{mock.port}", read_timeout_s=1.0)
    pub = Publisher("tcp://127.0.0.1:0")
    sub = Subscriber(pub.endpoint, ["estimate"])
    lat = []
    done = threading.Event()
    try:
        hx.connect()
        latch = StopLatch(hx.stop_now)
        monitor = EstimateMonitor(latch, estimate_limit_n=1.0, predict_limit_n=1.0)
        connect(pub, sub)

        def listen() -> None:  # the session's estimate receive loop
            while not done.is_set():
                msg = sub.recv(20)
                if msg is not None:
                    monitor.on_estimate(msg.header)

        th = threading.Thread(target=listen, name="bench-estimate-monitor", daemon=True)
        th.start()
        for k in range(trips):
            time.sleep(0.02)
            h = pub.publish("estimate", estimate_header(k, time.monotonic_ns(), k, 0, 2.0, 0, "x"))
            if not latch.wait_settled(2.0):
                raise RuntimeError(f"estimate-based stop {k} did not trip within 2 s")
            t_pub = int(h["t_pub_ns"])
            deadline = time.monotonic() + 2.0
            t24 = None
            while t24 is None and time.monotonic() < deadline:
                t24 = next(
                    (t for t, c in list(mock.command_log) if c == "#24" and t >= t_pub), None
                )
                if t24 is None:
                    time.sleep(0.001)
            if t24 is None:
                raise RuntimeError(f"stop {k}: no #24 at the mock within 2 s")
            lat.append((t24 - t_pub) / 1e6)
            latch.clear("bench")
        done.set()
        th.join()
    finally:
        done.set()
        sub.close()
        pub.close()
        hx.close()
        mock.close()
    return np.array(lat)


# ---------------------------------------------------------------- the report


def _build(args, name: str | None, naive: bool):
    import torch

    from inference import models
    from inference.runtime import StreamingEstimator

    bf16 = {"auto": "auto", "on": True, "off": False}[args.bf16]
    if args.checkpoint:
        if naive:
            return StreamingEstimator.from_checkpoint(
                args.checkpoint, args.device, bf16=False, fuse=False, reuse=False
            )
        return StreamingEstimator.from_checkpoint(
            args.checkpoint, args.device, bf16=bf16, compile=args.compile
        )
    torch.manual_seed(0)
    model = models.build(name)
    if naive:
        return StreamingEstimator(model, device=args.device, bf16=False, fuse=False, reuse=False)
    return StreamingEstimator(model, device=args.device, bf16=bf16, compile=args.compile)


def run(args: argparse.Namespace) -> str:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    volumes = recorded_session(args.data) if args.data else sine_session(rate_hz=args.rate)
    source = f"`{args.data}`" if args.data else "a rendered 0.5 Hz sine indentation (OCT mock)"
    names = [None] if args.checkpoint else list(dict.fromkeys(args.model))
    lines: list[str] = []
    for name in names:
        lines += _one_model(args, name, volumes, source)
        lines.append("")
    trips = trip_latency(args.trips)
    lines.append("### Estimate-based stop")
    lines.append("")
    if isinstance(trips, str):
        lines.append(f"Not measured: {trips}.")
    else:
        lines.append(
            f"Estimate publish -> `#24` received by the hexapod mock (Subscriber -> "
            f"rig.safety.EstimateMonitor -> StopLatch -> Hexapod.stop_now(), in this process; "
            f"{len(trips)} trips): p50 {_pct(trips, 50):.2f} ms, p99 {_pct(trips, 99):.2f} ms, "
            f"max {trips.max():.2f} ms."
        )
    lines.append(
        f"\n1-minute load average at the start: {load:.2f} on {os.cpu_count()} cores (the "
        "machine is shared; tails are scheduling as much as compute)."
    )
    return "\n".join(lines) + "\n"


def _one_model(args, name: str | None, volumes, source: str) -> list[str]:

    from inference.runtime import amx_available, flops_per_estimate

    est = _build(args, name, naive=False)
    naive = _build(args, name, naive=True)
    for i, v in enumerate(volumes[: est.history]):
        est.push(v, i, 0)
        naive.push(v, i, 0)
    t_warm = time.perf_counter()
    for _ in range(3):  # warm-up (and compilation, with --compile)
        est.estimate()
    warm_s = time.perf_counter() - t_warm
    flops = flops_per_estimate(est, volumes[0])
    peak = matmul_peak_flops()
    fast = replay(est, volumes, args.duration, args.rate, args.hwm)
    est.reset()
    ref = replay(naive, volumes, args.naive_duration, args.rate, args.hwm)

    def row(name: str, r: dict, duration: float) -> str:
        lat, comp = r["latency_ms"], r["compute_ms"]
        return (
            f"| {name} | {duration:.0f} | {r['published']} | {r['estimates']} | "
            f"{r['rate_hz']:.1f} | {r['skipped']} | {r['gaps']} | {_pct(lat, 50):.2f} | "
            f"{_pct(lat, 99):.2f} | {_pct(comp, 50):.2f} | {_pct(comp, 99):.2f} |"
        )

    d = est.describe()
    comp50 = _pct(fast["compute_ms"], 50)
    push_ms = est.preprocess_ns / 1e6
    # an estimate's work: the network on the window plus the per-frame layers of the frames it
    # encoded (those pushed since the last estimate, at most a window)
    per_estimate = flops["estimate"] + flops["push"] * fast["encoded_per_estimate"]
    achieved = per_estimate / (comp50 / 1e3)
    lines = [
        f"### {d['model']}",
        "",
        f"Model **{d['model']}** ({'checkpoint' if args.checkpoint else 'random init'}), "
        f"p = {d['p']}, f = {d['f']}, device {d['device']}, bf16 {d['bf16']} "
        f"(AMX: {amx_available()}), channels-last {d['channels_last']}, BN folded {d['fused']}, "
        f"per-frame reuse `{d['reuse']}`, torch.compile {d['compiled']}, "
        f"{d['threads']} torch threads. Volumes: {source}, replayed at {args.rate:g} Hz "
        f"through rig.bus -> rig.serve.EstimateService -> Subscriber (loopback TCP).",
        "",
        "| estimator | s | volumes | estimates | estimates/s | skipped | gaps | "
        "latency p50 (ms) | latency p99 (ms) | compute p50 (ms) | compute p99 (ms) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        row("streaming (this runtime)", fast, args.duration),
        row("naive: eager fp32 forward of the window", ref, args.naive_duration),
        "",
        f"Latency: volume publish -> estimate received by the benchmark's subscriber. Compute: "
        f"the service's `estimate()` call, which runs the cached per-frame layers of the frames "
        f"pushed since the last estimate (batched) and the rest of the network. `push()` "
        f"(preprocessing only): {push_ms:.2f} ms (last volume).",
        "",
        f"- Speed-up of one estimate over the naive forward (compute p50): "
        f"**{_pct(ref['compute_ms'], 50) / comp50:.1f}x**; estimates/s "
        f"{fast['rate_hz']:.1f} vs {ref['rate_hz']:.1f}.",
        f"- FLOPs: {flops['estimate'] / 1e9:.3f} GFLOP per estimate plus "
        f"{flops['push'] / 1e9:.3f} GFLOP per pushed volume (preprocessing included); the plain "
        f"forward of the window is {flops['window_forward'] / 1e9:.3f} GFLOP.",
        f"- {peak_precision()} matmul peak of this CPU, measured in this run (2048^3, {os.cpu_count()} "
        f"threads): {peak / 1e9:.0f} GFLOP/s; the estimator reaches {achieved / 1e9:.0f} "
        f"GFLOP/s = **{100 * achieved / peak:.1f} % of peak** (the FLOPs of an estimate with "
        f"its {fast['encoded_per_estimate']:.2f} newly encoded frames on average / compute p50).",
        f"- Warm-up: first 3 estimates took {warm_s:.2f} s"
        + (" (including torch.compile)." if args.compile else "."),
    ]
    lat99, comp_ref = _pct(fast["latency_ms"], 99), _pct(fast["compute_ms"], 50)
    if d["model"] == "resnet4d":
        ok = lat99 <= 1000 / 60 and fast["skipped"] == 0 and fast["gaps"] == 0
        lines.append(
            f"- Budget (ResNet4D, p99 <= 16.7 ms at 60 Hz, no skips): "
            f"**{'met' if ok else 'NOT met'}** (p99 {lat99:.2f} ms, {fast['skipped']} skipped)."
        )
    else:
        ok = lat99 < 2 * comp_ref
        lines.append(
            f"- No queue (p99 latency under two compute times, {2 * comp_ref:.1f} ms): "
            f"**{'met' if ok else 'NOT met'}** (p99 {lat99:.2f} ms); it holds "
            f"{fast['rate_hz']:.1f} estimates/s of the newest window, {fast['skipped']} volumes "
            f"skipped."
        )
    return lines

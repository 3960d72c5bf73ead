"""`rig bench session`: whole mock sessions as a user runs them, and where the CPU goes.

Each session is `rig session --mock --experiments 1 --duration S --truth FILE --quiet` in its
own process (with `--estimate CKPT` where the estimator runs), the mock rig and `rig serve` its
children as usual. While it runs, /proc gives the CPU of every process of the tree and of each
of their threads (named after their Python names through rig.bench.threadnames), over the
recorded experiment's span. Afterwards the experiment file and the truth file give the volumes
estimated of those received, the estimate latency (volume publish -> estimate publish, as
recorded), the largest gaps between accepted wrench records and between volumes against their
stale limits, and the volume and wrench time RMS against the truth. The benchmark's own
subscriber on the estimator's endpoint gives each estimate's compute time.

In one run: a session without the estimator, one with it, `rig serve` alone (the same child,
volumes published here at the OCT rate) and this CPU's matmul peak (bf16 with AMX, else
fp32) with the estimator's FLOPs. `--sessions N` adds a soak: N back-to-back sessions with the estimator, each of
`--soak-duration` s: a `stopped: force limit` is a real stop (the plan pressed past the limit),
every other status than `complete` a false trip (nothing on the mock was wrong). The sessions
plan to BENCH_DEPTH_MAX_MM unless the given config sets `[session] depth_max_mm`: the default
3 mm reaches the default 1.5 N limit on the mock material, and a real stop measures nothing.
Without --estimate, a random-init checkpoint of `--model` is written (weights do not change the
speed).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rig.bench.proc import CpuSampler
from rig.bench.session_measure import (
    analyse_experiment,
    cpu_rows,
    heard_estimates,
    pct,
    stale_limits_ms,
)
from rig.bench.threadnames import sitecustomize_dir
from rig.children import core_layout


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    parser.add_argument("--estimate", type=Path, metavar="CKPT", help="the estimator's checkpoint")
    parser.add_argument("--model", default="resnet4d", help="random-init model without --estimate")
    parser.add_argument("--duration", type=float, default=15.0, help="seconds per experiment")
    parser.add_argument("--serve-duration", type=float, default=15.0, help="rig serve alone (s)")
    parser.add_argument("--sessions", type=int, default=0, help="soak: N sessions with estimator")
    parser.add_argument("--soak-duration", type=float, default=30.0, help="seconds per soak one")
    add_config_option(parser)
    parser.add_argument("--seed", type=int, default=5, help="experiment parameter draws")
    parser.add_argument(
        "--out",
        type=Path,
        help="keep the sessions' files here (default: a temporary folder, removed at the end)",
    )
    parser.add_argument("--hog", action="store_true",
                        help="also run the sessions (and the soak) beside a CPU hog: two busy "
                             "processes at normal priority, ended with the benchmark")  # fmt: skip
    parser.add_argument("--no-baseline", action="store_true", help="skip the session without")
    parser.add_argument("--no-peak", action="store_true", help="skip the matmul peak and FLOPs")
    parser.add_argument(
        "--no-compare",
        action="store_true",
        help="skip the before/after runs (sessions with the other core layouts, rig serve "
        "alone with the earlier estimator)",
    )


# ---------------------------------------------------------------- set-up


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def random_checkpoint(model: str, path: Path) -> Path:
    """A random-init checkpoint of `model` in the format `rig train` writes."""
    import torch

    from inference import checkpoint, models
    from inference.checkpoint import FORMAT
    from inference.data import Preprocessing, representation_for

    torch.manual_seed(0)
    net = models.build(model)
    checkpoint.save(
        {
            "format": FORMAT, "model": model, "model_args": {"history": int(net.history)},
            "p": int(net.history), "f": 0, "representation": representation_for(net.input_kind),
            "preprocessing": Preprocessing().to_dict(), "state_dict": net.state_dict(),
        },
        path,
    )  # fmt: skip
    return path


BENCH_DEPTH_MAX_MM = 2.0  # the default plans' 3 mm reach the 1.5 N force limit on the mock


def session_config(path: Path, user: list[Path] | Path | None, estimate_port: int) -> Path:
    """The user's config (if any) with the bus on loopback: the session's on an ephemeral port,
    the estimates on `estimate_port` (the benchmark listens there too); plans to
    BENCH_DEPTH_MAX_MM unless it sets its own depth."""
    import tomli_w

    from rig.config import merge_files

    cfg = merge_files(user)[0]
    cfg.setdefault("session", {}).setdefault("depth_max_mm", BENCH_DEPTH_MAX_MM)
    cfg.setdefault("bus", {}).update(
        endpoint="tcp://127.0.0.1:0", estimate_endpoint=f"tcp://127.0.0.1:{estimate_port}"
    )
    path.write_text(tomli_w.dumps(cfg))
    return path


class EstimateListener:
    """Every estimate published on `endpoint`, with the time it arrived here."""

    def __init__(self, endpoint: str):
        from rig.bus import Subscriber

        self.sub = Subscriber(endpoint, ["estimate"], hwm=100_000)
        self.got: list[tuple[dict, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-estimates", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.sub.recv(50)
            if msg is not None:
                self.got.append((msg.header, time.monotonic_ns()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.sub.close()


def _env(names_dir: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(names_dir), env.get("PYTHONPATH", "")) if p)
    return env


# ---------------------------------------------------------------- one session


def run_one(
    ctx: dict,
    sid: str,
    duration: float,
    estimate: Path | None,
    core_layout_mode: str | None = None,
    extra: tuple = (),
) -> dict:
    """One `rig session --mock` in its own process: its measurements (see the module doc);
    `core_layout_mode`: its `[serve] core_layout`, else the benchmark's config's; `extra`: more
    options of the command (`--estimate-device cuda`)."""
    out, cfg_path = ctx["out"], ctx["config_path"]
    if core_layout_mode is not None:
        cfg_path = with_core_layout(
            cfg_path, core_layout_mode, out / f"bench-{core_layout_mode}.toml"
        )
    truth = out / f"truth-{sid}.h5"
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--config", str(cfg_path),
           "--experiments", "1", "--duration", f"{duration:g}", "--out", str(out / "runs"),
           "--truth", str(truth), "--session-id", sid, "--quiet", "--seed", str(ctx["seed"])]  # fmt: skip
    if estimate is not None:
        cmd += ["--estimate", str(estimate)]
    cmd += list(extra)
    listener = EstimateListener(ctx["estimate_endpoint"]) if estimate is not None else None
    log = out / f"{sid}.log"
    exp = out / "runs" / sid / "exp-000.h5"
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=ctx["env"])
        sampler = CpuSampler(proc.pid, {proc.pid: "rig session"}).start()
        t_start = None
        try:
            while proc.poll() is None:
                if t_start is None and exp.exists():
                    t_start, t_start_ns = time.monotonic(), time.monotonic_ns()
                time.sleep(0.05)
        except BaseException:
            proc.kill()
            raise
        finally:
            sampler.stop()
            if listener is not None:
                listener.close()
    r: dict = {"sid": sid, "estimator": estimate is not None, "exit": proc.returncode}
    text = log.read_text(errors="replace").splitlines()
    stops = [line.strip() for line in text if line.startswith("STOP:")]
    r.update(stale_trip_gap(stops))
    if t_start is None or not exp.exists():
        why = stops[0] if stops else " | ".join(text[-3:])
        r.update(status=f"stopped before recording (exit {proc.returncode}; {why})")
        return r
    r["cpu"] = sampler.usage(t_start, t_start + duration)
    r.update(analyse_experiment(exp, truth, ctx["limits"]))
    if listener is not None:
        t1 = t_start_ns + int(duration * 1e9)
        r["heard"] = heard_estimates(listener.got, t_start_ns, t1)
    return r


STALE_TRIP = re.compile(r"STOP: stale (wrench|volume) stream: no \w+ for ([0-9.]+) ms")


def stale_trip_gap(stops: list[str]) -> dict:
    """The gap a stale-stream stop measured (its STOP line: `no wrench for 103.6 ms`): the
    largest gap of a session that tripped, which its file may not hold."""
    for line in stops:
        m = STALE_TRIP.search(line)
        if m:
            return {"trip_stream": m.group(1), "trip_gap_ms": float(m.group(2))}
    return {}


def serve_alone(ctx: dict, estimate: Path, duration: float, extra: tuple = ()) -> dict:
    """`rig serve` (the child a session starts) fed volumes at the OCT rate from here."""
    from rig.bench.serve import sine_session
    from rig.bus import Publisher, volume_header
    from rig.children import EstimatorChild, pin_process

    rate = ctx["oct_rate_hz"]
    volumes = sine_session(n=120, rate_hz=rate)
    mask = os.sched_getaffinity(0)  # the child's core layout moves this process: put it back
    pub = Publisher("tcp://127.0.0.1:0")
    child = EstimatorChild(
        estimate, pub.endpoint, ctx["estimate_endpoint"], ctx["config_path"], extra=extra
    )
    child.env = ctx["env"]
    listener = EstimateListener(ctx["estimate_endpoint"])
    try:
        child.start(120.0)
        sampler = CpuSampler(child.proc.pid, {child.proc.pid: "rig serve"}).start()
        warm = 2.0  # the first seconds (connection, warm-up) are not measured, as in a session
        period, n = 1.0 / rate, int((duration + warm) * rate)
        t0 = time.monotonic() + 0.05
        for k in range(n):
            while (wait := t0 + k * period - time.monotonic()) > 0:
                time.sleep(wait)
            pub.publish("volume", volume_header(k, time.monotonic_ns()), volumes[k % len(volumes)])
        time.sleep(0.3)
        sampler.stop()
        t_a = t0 + warm  # monotonic() is monotonic_ns() in s: the same clock
        heard = heard_estimates(listener.got, int(t_a * 1e9), time.monotonic_ns())
        frames = {int(h["frame_index"]) for h, _ in listener.got}
        published = n - int(warm * rate)
        estimated = len([k for k in frames if k >= int(warm * rate)])
        return {"heard": heard, "published": published, "estimated": estimated,
                "cpu": sampler.usage(t_a, t0 + n * period)}  # fmt: skip
    finally:
        listener.close()
        child.close()
        pub.close()
        pin_process(os.getpid(), mask)


def peak_and_flops(estimate: Path) -> dict:
    """This CPU's bf16 matmul peak now (all cores) and the FLOPs of one estimate with one newly
    encoded frame (rig.bench.serve's and inference.runtime's measures)."""
    import torch

    from inference.runtime import StreamingEstimator, flops_per_estimate
    from rig.bench.serve import matmul_peak_flops, peak_precision, sine_session

    est = StreamingEstimator.from_checkpoint(estimate, "cpu")
    vols = sine_session(n=est.history)
    for i, v in enumerate(vols):
        est.push(v, i, 0)
    f = flops_per_estimate(est, vols[0])
    return {
        "flops": f["estimate"] + f["push"],
        "peak": matmul_peak_flops(),
        "precision": peak_precision(),
        "describe": est.describe(),
        "torch": torch.__version__,
    }


# ---------------------------------------------------------------- the report


def context(out: Path, config: list[Path] | Path | None = None, seed: int = 5) -> dict:
    """What every run of one benchmark shares: its folder, config (the user's with the bus on
    loopback), estimate endpoint, environment (thread names), stale limits and OCT rate."""
    from rig.config import load

    out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    cfg_path = session_config(out / "bench.toml", config, port)
    cfg = load(cfg_path)
    names = sitecustomize_dir()
    return {
        "out": out, "config_path": cfg_path, "seed": seed,
        "estimate_endpoint": f"tcp://127.0.0.1:{port}", "env": _env(names), "names_dir": names,
        "limits": stale_limits_ms(cfg), "oct_rate_hz": cfg["oct"]["rate_hz"],
        "core_layout": cfg["serve"]["core_layout"],
    }  # fmt: skip


def with_core_layout(cfg_path: Path, mode: str, out: Path) -> Path:
    """A copy of the benchmark's config with `[serve] core_layout = mode`."""
    import tomllib

    import tomli_w

    data = tomllib.loads(Path(cfg_path).read_text())
    data.setdefault("serve", {})["core_layout"] = mode
    out.write_text(tomli_w.dumps(data))
    return out


def run(args: argparse.Namespace) -> str:
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="rig-bench-session-"))
    ctx = context(out, args.config, args.seed)
    try:
        return _run(args, out, ctx)
    finally:  # the sessions' files (~250 MB each) stay only with --out
        shutil.rmtree(ctx["names_dir"], ignore_errors=True)
        if not args.out:
            shutil.rmtree(out, ignore_errors=True)


def _run(args: argparse.Namespace, out: Path, ctx: dict) -> str:
    ckpt = args.estimate or random_checkpoint(args.model, out / f"{args.model}-random.pt")
    load0 = os.getloadavg()[0]
    peak = None if args.no_peak else peak_and_flops(ckpt)
    results = []
    if not args.no_baseline:
        results.append(run_one(ctx, "without", args.duration, None))
    results.append(run_one(ctx, "with", args.duration, ckpt))
    if not args.no_compare:
        for mode in ("estimator", "split", "off"):
            if core_layout(mode=mode) == core_layout(mode=ctx["core_layout"]):
                continue  # what `with` (the configured layout) ran already
            sid = f"with-{'unpinned' if mode == 'off' else mode}"
            results.append(run_one(ctx, sid, args.duration, ckpt, core_layout_mode=mode))
    alone = serve_alone(ctx, ckpt, args.serve_duration)
    earlier = None
    if not args.no_compare:
        earlier = serve_alone(ctx, ckpt, args.serve_duration, ("--earlier-path",))
    soak = [run_one(ctx, f"soak-{i:03d}", args.soak_duration, ckpt) for i in range(args.sessions)]
    hogged: list[dict] = []
    if args.hog:
        hogged, soak_hog = _beside_a_hog(args, ctx, ckpt)
        soak = {"": soak, " beside the hog": soak_hog}
    return report(args, ctx, ckpt, results + hogged, alone, earlier, soak, peak, load0)


def _beside_a_hog(args: argparse.Namespace, ctx: dict, ckpt: Path) -> tuple[list, list]:
    """The baseline and `with` sessions again, and the soak, beside two busy processes; each
    session id ends in `-hog`. The hog's own limit covers them all with a margin."""
    from rig.bench.hog import CpuHog

    n = (0 if args.no_baseline else 1) + 1
    limit = 3.0 * (n * (args.duration + 40.0) + args.sessions * (args.soak_duration + 40.0))
    out = []
    with CpuHog(2, limit_s=limit) as hog:
        if not args.no_baseline:
            out.append(run_one(ctx, "without-hog", args.duration, None))
        out.append(run_one(ctx, "with-hog", args.duration, ckpt))
        soak = [run_one(ctx, f"soak-hog-{i:03d}", args.soak_duration, ckpt)
                for i in range(args.sessions)]  # fmt: skip
        if hog.running < hog.processes:
            raise RuntimeError(f"the hog ended before the sessions did ({hog.running} of "
                               f"{hog.processes} still running): its limit {limit:g} s was short")  # fmt: skip
    return out, soak


def session_rows(results: list[dict], limits: dict) -> list[str]:
    """The table of sessions' statuses, estimates, latency, watchdog margins and sync."""
    lines = [
        "| session | status | volumes | estimated | latency p50 / p99 / max (ms) | "
        f"wrench gap max (ms, limit {limits['wrench']:.0f}) | "
        f"volume gap max (ms, limit {limits['volume']:.0f}) | volume / wrench sync RMS (ms) |",
        "|---|---|---:|---:|---|---:|---:|---|",
    ]
    for r in results:
        if "volumes" not in r:
            status = r["status"].replace("|", "/")  # a log tail in a table cell
            lines.append(f"| {r['sid']} | {status} | | | | | | |")
            continue
        lat = r["estimate_latency_ms"]
        est = (
            f"{r['estimated']} ({100 * r['estimated'] / max(1, r['volumes']):.1f} %)"
            if r["estimator"]
            else "-"
        )
        lat_txt = (
            f"{pct(lat, 50):.1f} / {pct(lat, 99):.1f} / {lat.max():.1f}"
            if r["estimator"] and lat.size
            else "-"
        )
        lines.append(
            f"| {r['sid']} | {r['status']} | {r['volumes']} | {est} | {lat_txt} | "
            f"{r['wrench_gap_max_ms']:.1f} ({100 * r['wrench_gap_margin']:.0f} %) | "
            f"{r['volume_gap_max_ms']:.1f} ({100 * r['volume_gap_margin']:.0f} %) | "
            f"{r['volume_sync_rms_ms']:.3f} / {r['wrench_sync_rms_ms']:.3f} |"
        )
    return lines


def _alone_line(name: str, a: dict) -> str:
    h = a["heard"]
    return (
        f"| {name} | {a['estimated']} of {a['published']} | {pct(h['latency_ms'], 50):.2f} | "
        f"{pct(h['latency_ms'], 99):.2f} | {pct(h['compute_ms'], 50):.2f} | "
        f"{pct(h['compute_ms'], 99):.2f} |"
    )


def report(args, ctx, ckpt, results, alone, earlier, soak, peak, load0) -> str:
    limits = ctx["limits"]
    lines = [
        f"Sessions: `rig session --mock --experiments 1 --duration {args.duration:g} --quiet` "
        f"(seed {args.seed}), with `--estimate {ckpt.name}` where the estimator runs; the "
        "mock rig and `rig serve` are its children. `with` uses the default core layout "
        f"(rig.children.core_layout, `[serve] core_layout = {ctx['core_layout']!r}`; "
        "auto: nothing pinned below 4 cores), "
        "`with-estimator` the estimator alone on the last core, `with-split` the estimator "
        "there and everything else on the others, `with-unpinned` none (the layouts that "
        "differ from the default are run). Latency: volume publish -> estimate publish "
        "(`/estimate/latency_ns`); estimated: recorded volumes that got an estimate; gaps: "
        "between accepted records' receive times in the file, against the stale limit "
        "([safety] `*_stale_periods` x period); sync: recorded times against the truth file.",
        "",
        *session_rows(results, limits),
        "",
        "CPU over the recorded experiment (100 % = one core; threads named after their Python "
        "names, `main` the main thread, `python` unnamed native threads such as torch's pool):",
        "",
        "| session / process | CPU | busy threads |",
        "|---|---:|---|",
    ]
    for r in results:
        for row in cpu_rows(r.get("cpu", {})):
            lines.append(f"| {r['sid']}: " + row[2:])
    for name, a in (("serve alone", alone), ("serve alone, earlier", earlier)):
        for row in cpu_rows(a["cpu"]) if a else []:
            lines.append(f"| {name}: " + row[2:])
    lines += [
        "",
        f"`rig serve` alone: the same child, fed {ctx['oct_rate_hz']:g} Hz of rendered volumes "
        f"by the benchmark for {args.serve_duration:g} s after 2 s of warm-up; `earlier` is "
        "`rig serve --earlier-path` (the estimator before issue #13). Latency: volume "
        "publish -> estimate publish; compute: the estimate() call.",
        "",
        "| rig serve alone | estimated | latency p50 (ms) | p99 (ms) | compute p50 (ms) | "
        "p99 (ms) |",
        "|---|---:|---:|---:|---:|---:|",
        _alone_line("this estimator", alone),
    ]
    if earlier is not None:
        lines.append(_alone_line("earlier (--earlier-path)", earlier))
    lines.append("")
    lines += _budgets(results, alone, peak)
    lines += _hog_budgets(results)
    for label, runs in soak.items() if isinstance(soak, dict) else [("", soak)]:
        if runs:
            lines += _soak(runs, args, limits, label)
    lines.append(f"\n1-minute load average at the start: {load0:.2f} on {os.cpu_count()} cores.")
    return "\n".join(lines) + "\n"


def _ok(cond: bool) -> str:
    return "**met**" if cond else "**NOT met**"


def _budgets(results, alone, peak) -> list[str]:
    withe = next((r for r in results if r["sid"] == "with"), None)
    out = ["Budgets (issue #13; `with` against `rig serve` alone):", ""]
    if withe is None or "volumes" not in withe:
        why = "not run" if withe is None else withe["status"]
        out.append(f"- in session: not measured, the session recorded nothing ({why})")
        withe = {}
    else:
        lat = withe["estimate_latency_ms"]
        share = withe["estimated"] / max(1, withe["volumes"])
        p99, p99_alone = pct(lat, 99), pct(alone["heard"]["latency_ms"], 99)
        sync = max(withe["volume_sync_rms_ms"], withe["wrench_sync_rms_ms"])
        out += [
            f"- session `{withe['status']}` (no false trip): {_ok(withe['status'] == 'complete')}"
            + (
                " (a real stop: the plan pressed past the force limit)"
                if withe["status"] == FORCE_STOP
                else ""
            ),  # fmt: skip
            f"- volumes estimated >= 99 %: {_ok(share >= 0.99)} ({100 * share:.1f} %)",
            f"- in-session p99 <= 16.7 ms: {_ok(p99 <= 16.7)} ({p99:.2f} ms)",
            f"- in-session p99 <= 1.5 x serve-alone p99: {_ok(p99 <= 1.5 * p99_alone)} "
            f"({p99:.2f} vs {p99_alone:.2f} ms, {p99 / p99_alone:.2f} x)",
            f"- largest wrench gap < half the stale limit: "
            f"{_ok(withe['wrench_gap_margin'] < 0.5)} "
            f"({100 * withe['wrench_gap_margin']:.0f} % of it)",
            f"- volume and wrench time RMS <= 0.5 ms with the estimator: {_ok(sync <= 0.5)} "
            f"({withe['volume_sync_rms_ms']:.3f} / {withe['wrench_sync_rms_ms']:.3f} ms)",
        ]
    if peak is not None:
        comp = withe.get("heard", {}).get("compute_ms", np.zeros(0))
        for name, c in (("in session", comp), ("serve alone", alone["heard"]["compute_ms"])):
            if c.size:
                frac = peak["flops"] / (pct(c, 50) / 1e3) / peak["peak"]
                out.append(
                    f"- estimator >= 25 % of the {peak['precision']} peak ({name}): "
                    f"{_ok(frac >= 0.25)} "
                    f"({100 * frac:.1f} %: {peak['flops'] / 1e9:.3f} GFLOP per estimate with "
                    f"one new frame in {pct(c, 50):.2f} ms p50; peak {peak['peak'] / 1e9:.0f} "
                    f"GFLOP/s, a 2048^3 {peak['precision']} matmul on all cores, measured in this run before "
                    "the sessions: a loaded machine lowers it, and raises this fraction)"
                )
        d = peak["describe"]
        out.append(
            f"- estimator: {d['model']}, bf16 {d['bf16']}, channels-last {d['channels_last']}, "
            f"fused blocks {d['blocks']}, reuse `{d['reuse']}`, compiled {d['compiled']}, "
            f"torch {peak['torch']}"
        )
    return [*out, ""]


FORCE_STOP = "stopped: force limit"


def _hog_budgets(results: list[dict]) -> list[str]:
    """Issue #22's budgets for the sessions run beside the hog (`--hog`)."""
    rows = {r["sid"]: r for r in results if r["sid"].endswith("-hog")}
    if not rows:
        return []
    out = ["Beside the hog (two busy processes at normal priority, `--hog`):", ""]
    for sid, r in rows.items():
        if "volumes" not in r:
            out.append(f"- `{sid}`: recorded nothing ({r['status']}): **NOT met**")
            continue
        out.append(f"- `{sid}` ends `{r['status']}`, no stale trip: "
                   f"{_ok(r['status'] in ('complete', FORCE_STOP))}")  # fmt: skip
        if r["estimator"]:
            lat = r["estimate_latency_ms"]
            share = r["estimated"] / max(1, r["volumes"])
            out.append(f"- `{sid}` volumes estimated >= 99 %: {_ok(share >= 0.99)} "
                       f"({100 * share:.1f} %)")  # fmt: skip
            out.append(f"- `{sid}` p99 <= 33 ms (two volume periods): "
                       f"{_ok(lat.size > 0 and pct(lat, 99) <= 33.0)} "
                       f"({pct(lat, 99):.1f} ms)" if lat.size else f"- `{sid}`: no estimate heard")  # fmt: skip
        out.append(f"- `{sid}` largest wrench gap {r['wrench_gap_max_ms']:.1f} ms "
                   f"({100 * r['wrench_gap_margin']:.0f} % of the stale limit)")  # fmt: skip
    return [*out, ""]


def _soak(soak: list[dict], args, limits, label: str = "") -> list[str]:
    trips = [r for r in soak if r.get("status") not in ("complete", FORCE_STOP)]
    real = [r for r in soak if r.get("status") == FORCE_STOP]
    gaps = np.concatenate([r["wrench_gaps_ms"] for r in soak if "wrench_gaps_ms" in r] or [[]])
    worst = max(
        (
            max(r.get("wrench_gap_max_ms", 0.0), r.get("trip_gap_ms", 0.0))
            if r.get("trip_stream", "wrench") == "wrench"
            else r.get("wrench_gap_max_ms", 0.0)
            for r in soak
        ),
        default=float("nan"),
    )
    out = [
        f"Soak{label}: {len(soak)} back-to-back sessions of {args.soak_duration:g} s with the "
        f"estimator: **{len(soak) - len(trips) - len(real)} complete, {len(trips)} false "
        f"trips, {len(real)} real stops (force limit)**"
        + (" (" + "; ".join(f"{r['sid']}: {r.get('status')}" for r in trips) + ")" if trips else "")
        + ".",
        "",
        f"Wrench gap distribution over the soak ({gaps.size} gaps): p50 {pct(gaps, 50):.2f} ms, "
        f"p99.9 {pct(gaps, 99.9):.2f} ms, p99.99 {pct(gaps, 99.99):.2f} ms; the largest, with "
        f"the gaps that stopped a session (their STOP lines): {worst:.1f} ms against the "
        f"{limits['wrench']:.0f} ms stale limit.",
        "",
    ]
    return out

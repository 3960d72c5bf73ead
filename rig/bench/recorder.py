"""`rig bench recorder`: how fast experiment files can be written, per compression, and file size.

1. Writer throughput: for each compression (h5py lzf, gzip level 1 with shuffle, none; Blosc/Zstd
   only where `hdf5plugin` is installed — the writer does not offer it otherwise), the highest
   sustained volume rate of ExperimentWriter on disk with every stream written alongside in the
   real-time proportions (8.33 wrench rows, 0.42 poses, one label per volume), flushing as in a
   session. Volumes come from the OCT mock's renderer (speckle, attenuation, structure, both
   materials, varied indentation), so the compression ratio is that of realistic data.
2. The full Recorder at 5x real time (300 volumes/s, 2500 wrench/s, 125 poses/s from producer
   threads through the bounded queues) with the chosen compression: achieved rates and drops.

The default compression is the one with the smallest files among those holding >= 5x headroom.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

REAL_VOLUME_HZ = 60.0
REAL_WRENCH_HZ = 500.0
REAL_POSE_HZ = 25.0
HEADROOM = 5.0


class _Vol(NamedTuple):
    frame_index: int
    t_ns: int
    t_recv_ns: int
    data: np.ndarray


class _Wr(NamedTuple):
    t_ns: int
    t_recv_ns: int
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple
    wrench: tuple


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=4.0, help="per compression")
    parser.add_argument("--recorder-seconds", type=float, default=6.0)
    parser.add_argument("--volumes", type=int, default=24, help="distinct rendered volumes")
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: temp)")


def volumes(n: int, shape=(32, 32, 430)) -> tuple[np.ndarray, str]:
    try:
        from mocks.oct import Renderer, Surface
    except ImportError:  # the renderer is the realistic source; this is only a fallback
        rng = np.random.default_rng(0)
        z = np.arange(shape[2])
        prof = np.where(z > 100, 30000 * np.exp(-(z - 100) / 120.0), 2000)
        speckle = rng.rayleigh(1.0, (n, *shape))
        return np.clip(prof * speckle, 0, 65535).astype(np.uint16), "synthetic speckle"
    r = Renderer(shape, seed=1)
    out = []
    for i in range(n):
        s = Surface(
            indentation_mm=3.0 * i / max(1, n - 1),
            tip_x_mm=0.3 * np.sin(i),
            tip_y_mm=0.2 * np.cos(i),
            roi_offset_mm=(0.1 * i, -0.05 * i),
            material="tissue" if i % 2 else "phantom",
        )
        out.append(r.render(s))
    return np.stack(out), "mocks.oct.render (phantom and tissue, 0-3 mm)"


def compressions() -> list[str]:
    try:
        import hdf5plugin  # noqa: F401
    except ImportError:
        return ["lzf", "gzip", "none"]
    return ["lzf", "gzip", "blosc-lz4", "blosc-zstd", "none"]


def _writer(path: Path, compression: str):
    from recorder.writer import ExperimentWriter

    return ExperimentWriter(
        path,
        session_id="bench",
        experiment_index=0,
        rig_config_text="",
        trajectory_json={},
        software_version="bench",
        compression=compression,
        flush_interval_s=0.5,
    )


def writer_throughput(vols: np.ndarray, compression: str, seconds: float, d: Path) -> dict:
    path = d / f"bench-{compression}.h5"
    w = _writer(path, compression)
    wrench_per_vol = REAL_WRENCH_HZ / REAL_VOLUME_HZ
    pose_per_vol = REAL_POSE_HZ / REAL_VOLUME_HZ
    n = wrench_done = poses_done = 0
    t_start = time.perf_counter()
    t_ns = 0
    while time.perf_counter() - t_start < seconds:
        w.append_volume(n, t_ns, t_ns, vols[n % len(vols)])
        w.append_label(0.5, (0.0, 0.0, 0.5), True)
        m = int((n + 1) * wrench_per_vol) - wrench_done
        if m:
            k = np.arange(wrench_done, wrench_done + m)
            w.append_wrenches(
                k * 2_000_000, k * 2_000_000, k, k, np.zeros(m, np.uint32),
                np.zeros((m, 6), np.int32), np.zeros((m, 6)), np.zeros((m, 3)),
            )  # fmt: skip
            wrench_done += m
        if int((n + 1) * pose_per_vol) > poses_done:
            w.append_pose(t_ns, np.zeros(6), np.zeros(6))
            poses_done += 1
        n += 1
        t_ns += 16_666_667
    w.close("complete")
    elapsed = time.perf_counter() - t_start
    size = path.stat().st_size
    path.unlink()
    rate = n / elapsed
    bytes_per_min = size / n * REAL_VOLUME_HZ * 60  # every stream's rows included
    return {
        "compression": compression,
        "volumes_per_s": rate,
        "headroom": rate / REAL_VOLUME_HZ,
        "ratio": vols[0].nbytes * n / size,
        "mb_per_min": bytes_per_min / 1e6,
        "n": n,
    }


def recorder_at(vols: np.ndarray, compression: str, seconds: float, d: Path, factor: float):
    from recorder.recorder import Recorder

    path = d / f"bench-recorder-{compression}.h5"
    rec = Recorder(_writer(path, compression), queue_size=4096).start()
    stop = threading.Event()
    t0 = time.monotonic_ns()

    def paced(rate_hz: float, fn) -> None:
        period = 1e9 / rate_hz
        k = 0
        while not stop.is_set():
            now = time.monotonic_ns()
            while t0 + k * period <= now:
                fn(k, int(t0 + k * period))
                k += 1
            time.sleep(0.0005)

    def wrench(k, t):
        rec.put_wrench(_Wr(t, t, k, k, 0, (0,) * 6, (0.0,) * 6), (0.0, 0.0, 0.5))

    def volume(k, t):
        rec.put_volume(_Vol(k, t, t, vols[k % len(vols)]))

    def pose(k, t):
        rec.put_pose(t, np.zeros(6), np.zeros(6))

    threads = [
        threading.Thread(target=paced, args=(REAL_WRENCH_HZ * factor, wrench)),
        threading.Thread(target=paced, args=(REAL_VOLUME_HZ * factor, volume)),
        threading.Thread(target=paced, args=(REAL_POSE_HZ * factor, pose)),
    ]
    cpu0 = time.process_time()
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    elapsed = (time.monotonic_ns() - t0) * 1e-9
    c = rec.close("complete")
    cpu = time.process_time() - cpu0
    path.unlink()
    return c, elapsed, cpu


def choose(rows: list[dict]) -> tuple[str, str]:
    """Smallest files among those with >= 5x headroom; within 5 % of `none`'s size, `none`
    (files any HDF5 reader opens without a filter plugin)."""
    ok = [r for r in rows if r["headroom"] >= HEADROOM]
    if not ok:
        best = max(rows, key=lambda r: r["volumes_per_s"])
        return best["compression"], "none reached 5x headroom; the fastest"
    best = max(ok, key=lambda r: r["ratio"])
    plain = next((r for r in ok if r["compression"] == "none"), None)
    if plain is not None and best["ratio"] < 1.05 * plain["ratio"]:
        return "none", (
            f"{best['compression']} saves under 5 % here; `none` needs no filter to read"
            if best is not plain
            else "the smallest files with >= 5x headroom"
        )
    return best["compression"], "the smallest files with >= 5x headroom"


def run(args: argparse.Namespace) -> str:
    vols, source = volumes(args.volumes)
    load = os.getloadavg()[0]
    tmp = None
    if args.dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="rig-bench-recorder-")
        d = Path(tmp.name)
    else:
        d = args.dir
        d.mkdir(parents=True, exist_ok=True)
    try:
        rows = [writer_throughput(vols, c, args.seconds, d) for c in compressions()]
        chosen, why = choose(rows)
        counters, elapsed, cpu = recorder_at(vols, chosen, args.recorder_seconds, d, HEADROOM)
    finally:
        if tmp is not None:
            tmp.cleanup()
    names = {
        "lzf": "lzf + shuffle",
        "gzip": "gzip-1 + shuffle",
        "blosc-lz4": "Blosc LZ4-5 + shuffle (hdf5plugin)",
        "blosc-zstd": "Blosc Zstd-1 + shuffle (hdf5plugin)",
        "none": "none",
    }
    plugin = (
        "Blosc via hdf5plugin included"
        if "blosc-lz4" in compressions()
        else "hdf5plugin is not installed, so Blosc/Zstd was not benchmarked"
    )
    lines = [
        f"Volumes: {vols.shape[1:]} uint16 from {source}, {len(vols)} distinct; every stream "
        "written alongside in real-time proportions (8.33 wrench rows, 1 label, 0.42 poses per "
        f"volume), one chunk per volume, SWMR, flush every 0.5 s; {plugin}. Disk: "
        f"{d if args.dir else 'the temp dir'}; load average before: {load:.1f}.",
        "",
        "| compression | volumes/s sustained | headroom vs 60 Hz | compression ratio | "
        "file size per minute at 60 Hz |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {names[r['compression']]} | {r['volumes_per_s']:.0f} | {r['headroom']:.1f}x | {r['ratio']:.3f} | "
            f"{r['mb_per_min'] / 1000:.2f} GB |"
        )
    v, wr = counters["volume"], counters["wrench"]
    lines += [
        "",
        f"Chosen default: `{chosen}` ({why}).",
        "",
        f"Full Recorder at 5x real time with `{chosen}` for {elapsed:.1f} s (producer threads "
        "through the bounded queues, labels online):",
        "",
        "| stream | offered rate | written/s | received | written | dropped |",
        "|---|---:|---:|---:|---:|---:|",
        f"| volume | {REAL_VOLUME_HZ * HEADROOM:.0f}/s | {v['written'] / elapsed:.0f} | "
        f"{v['received']} | {v['written']} | {v['dropped']} |",
        f"| wrench | {REAL_WRENCH_HZ * HEADROOM:.0f}/s | {wr['written'] / elapsed:.0f} | "
        f"{wr['received']} | {wr['written']} | {wr['dropped']} |",
        f"| pose | {REAL_POSE_HZ * HEADROOM:.0f}/s | "
        f"{counters['pose']['written'] / elapsed:.0f} | {counters['pose']['received']} | "
        f"{counters['pose']['written']} | {counters['pose']['dropped']} |",
        "",
        f"Process CPU during that run: {cpu / elapsed:.2f} cores (producers + writer).",
    ]
    return "\n".join(lines)

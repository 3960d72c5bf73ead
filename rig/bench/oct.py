"""`rig bench oct`: the OCT mock's render rate, the grabber's receive throughput, preprocessing.

Render: one core, one Renderer, volumes per second of CPU time (60 Hz is real time).
Receive: the mock runs in its own process (so it does not share our GIL), asked for far more than
60 Hz; the StreamGrabber's delivered volumes per second and MB/s is what the receive path
sustains on this machine; the pure decoder's MB/s is measured alone too.
Preprocess: per volume, downsample_depth (numpy single and batch, torch batch) against
scipy.ndimage.zoom, in the same run; depth map and pseudo volume too.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--render-volumes", type=int, default=600)
    parser.add_argument("--seconds", type=float, default=3.0, help="receive measurement")
    parser.add_argument("--rate", type=float, default=2000.0, help="mock frame rate asked for")
    parser.add_argument("--batch", type=int, default=64, help="preprocess batch size")
    parser.add_argument("--zoom-volumes", type=int, default=20)


def _per_call(fn, n: int) -> float:
    """CPU seconds per call (core-seconds: on a shared machine wall time says more about the
    other tenants than about the code)."""
    fn()
    t = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t) / n


def _mock_process(rate_hz: float, conn) -> None:
    from mocks.oct import OCTMock

    m = OCTMock(rate_hz=rate_hz)
    ready = m.start()
    conn.send(ready["tcp"])
    conn.recv()  # stop
    conn.send(dict(m.stats))
    m.close()


def _blast_process(conn) -> None:
    """A raw sender: pre-encoded volumes as fast as TCP takes them (the grabber alone)."""
    import socket
    import struct
    import zlib

    from drivers.oct.protocol import encode_header

    v = np.random.default_rng(0).integers(0, 65535, (32, 32, 430), dtype=np.uint16)
    payload = v.tobytes()
    crc = struct.pack("<I", zlib.crc32(payload))
    srv = socket.create_server(("127.0.0.1", 0))
    conn.send(f"127.0.0.1:{srv.getsockname()[1]}")
    c, _ = srv.accept()
    c.settimeout(0.5)
    k = 0
    t0 = time.monotonic_ns()
    while not conn.poll():
        try:
            c.sendall(encode_header(k, time.monotonic_ns() - t0, v.shape, v.dtype) + payload + crc)
        except OSError:
            break
        k += 1
    conn.recv()
    conn.send({"sent": k})
    c.close()
    srv.close()


def bench_render(n: int) -> list[str]:
    from mocks.oct import Renderer, Surface

    r = Renderer()
    rows = []
    for material in ("phantom", "tissue"):
        s = Surface(indentation_mm=0.4, tip_x_mm=0.3, material=material, tilt_deg=(2.0, 1.0))
        k = iter(range(10**9))
        dt = _per_call(
            lambda s=s, k=k: r.render(s._replace(indentation_mm=0.4 + next(k) * 1e-4)), n
        )
        rows.append(
            f"| render {material} (32, 32, 430) uint16 | {dt * 1e3:.2f} ms | {1 / dt:.0f} vol/s "
            f"| {1 / dt / 60:.1f}x real time |"
        )
    return rows


def bench_decode() -> str:
    from drivers.oct.protocol import Decoder, encode_frame

    v = np.random.default_rng(0).integers(0, 65535, (32, 32, 430), dtype=np.uint16)
    frames = [encode_frame(i, i, v) for i in range(60)]
    dec = Decoder()

    def run() -> None:
        for f in frames:
            dec.feed(f)

    dt = _per_call(run, 3) / len(frames)
    return f"| decode one frame (pure codec) | {dt * 1e3:.2f} ms | {len(frames[0]) / dt / 1e6:.0f} MB/s | {1 / dt:.0f} vol/s |"


def bench_receive(seconds: float, rate: float, blast: bool = False) -> list[str]:
    from drivers.oct import StreamGrabber

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    target, targs = (_blast_process, (child,)) if blast else (_mock_process, (rate, child))
    p = ctx.Process(target=target, args=targs, daemon=True)
    p.start()
    try:
        addr = parent.recv()
        with StreamGrabber(f"tcp://{addr}", queue_size=100000) as g:
            g.start()
            g.get(timeout=5)
            n0, b0, t0 = g.counters["received"], g.counters["bytes"], time.monotonic()
            time.sleep(seconds)
            n1, b1, t1 = g.counters["received"], g.counters["bytes"], time.monotonic()
            counters = dict(g.counters)
        parent.send("stop")
        stats = parent.recv()
    finally:
        p.join(timeout=10)
        if p.is_alive():
            p.terminate()
    vps = (n1 - n0) / (t1 - t0)
    what = (
        "receive from a raw sender of pre-encoded frames (own process)"
        if blast
        else f"receive from the OCT mock asked for {rate:.0f} Hz (own process)"
    )
    sent = f"sender sent {stats['sent']}" + ("" if blast else f", late {stats['late']}")
    return [
        f"| {what} | {1e3 / vps:.2f} ms | {(b1 - b0) / (t1 - t0) / 1e6:.0f} MB/s | "
        f"{vps:.0f} vol/s ({vps / 60:.1f}x real time); dropped {counters['dropped']}, "
        f"corrupted {counters['corrupted']}, {sent} |",
    ]


def bench_preprocess(batch: int, zoom_n: int) -> list[str]:
    import torch
    from scipy import ndimage

    from inference.preprocess import (
        depth_map,
        downsample_depth,
        downsample_depth_torch,
        normalize_minmax,
        pseudo_volume,
    )
    from mocks.oct import Renderer, Surface

    torch.set_num_threads(1)
    r = Renderer()
    vols = np.stack([r.render(Surface(indentation_mm=0.01 * i)) for i in range(batch)])
    v = vols[0]
    tv = torch.from_numpy(vols.astype(np.float32))
    rows = []
    t_zoom = _per_call(lambda: ndimage.zoom(v, (1, 1, 32 / 430), order=3), zoom_n)
    t_one = _per_call(lambda: downsample_depth(v), 200)
    t_batch = _per_call(lambda: downsample_depth(vols), 5) / batch
    t_torch = _per_call(lambda: downsample_depth_torch(tv), 5) / batch
    err = np.max(np.abs(downsample_depth(v) - ndimage.zoom(v, (1, 1, 32 / 430), order=3)))
    rows.append(f"| scipy.ndimage.zoom order=3, one volume | {t_zoom * 1e3:.2f} ms | 1x | |")
    for name, t in (
        ("downsample_depth numpy, one uint16 volume", t_one),
        (f"downsample_depth numpy, batch {batch}, per volume", t_batch),
        (f"downsample_depth torch (1 thread), batch {batch} float32, per volume", t_torch),
    ):
        rows.append(f"| {name} | {t * 1e3:.3f} ms | {t_zoom / t:.0f}x faster | |")
    rows.append(f"| max abs difference to zoom (counts of 65535) | {err:.3f} | | |")
    t_dm = _per_call(lambda: depth_map(v), 200)
    t_ps = _per_call(lambda: pseudo_volume(depth_map(v)), 200)
    t_mm = _per_call(lambda: normalize_minmax(downsample_depth(v)), 200)
    rows.append(f"| depth_map (full depth) | {t_dm * 1e3:.3f} ms | | |")
    rows.append(f"| pseudo_volume(depth_map) | {t_ps * 1e3:.3f} ms | | |")
    rows.append(f"| normalize_minmax(downsample_depth) | {t_mm * 1e3:.3f} ms | | |")
    return rows


def run(args: argparse.Namespace) -> str:
    head = ["| what | time | throughput | |", "|---|---|---|---|"]
    rows = bench_render(args.render_volumes)
    rows.append(bench_decode())
    rows += bench_receive(args.seconds, args.rate)
    rows += bench_receive(args.seconds, args.rate, blast=True)
    rows += bench_preprocess(args.batch, args.zoom_volumes)
    note = (
        "Real time is 60 volumes/s (16.7 ms per volume). Render, decode and preprocessing "
        "times are CPU time per volume (core-seconds; torch set to 1 thread), which a loaded "
        "shared machine does not inflate. The receive figures are wall-clock: the StreamGrabber "
        "reading (a) the mock in another process asked for far more than it can render and "
        "send, bounded by the slower of the two, and (b) a raw sender of pre-encoded frames, "
        "the grabber's own ceiling; both depend on the machine's load."
    )
    return "\n".join(head + rows) + "\n\n" + note

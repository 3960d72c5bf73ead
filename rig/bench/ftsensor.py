"""`rig bench ftsensor`: the Net F/T receive path against the mock, on loopback.

1. Cost per record of the receive path (unpack, sequence accounting, de-jitter fit, queue), alone
   and with the safety listener (ForceChain.process_one + magnitude), fed pre-packed datagrams.
2. The highest RDT output rate (of --rates) held for --duration s with no loss: the mock streams,
   a consumer drains every 50 ms like the recorder, and a rate passes when every record sent was
   received once, in order, with no overflow.
3. The de-jitter residual against the mock's send times at 500 Hz with 1 ms jitter and 100 ppm
   drift, next to the raw receive-time scatter; and again with the link holding the datagrams
   for 400 ms every 2 s (a receiver that stalls: each hold arrives in one burst).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per rate (10)")
    parser.add_argument("--rates", default="500,1000,2000,7000", help="Hz, comma-separated")
    parser.add_argument("--records", type=int, default=50000, help="records for the cost test")
    parser.add_argument("--jitter-duration", type=float, default=10.0, help="seconds (10)")


class _Truth:
    def __init__(self):
        self.sent: dict[int, int] = {}

    def netft_sent(self, t_send_ns, rdt_sequence, ft_sequence, counts, wrench_true, t_emit_ns=None):
        self.sent[ft_sequence] = t_send_ns


def _cost(n: int) -> list[str]:
    from drivers.ftsensor import codec
    from drivers.ftsensor.calibration import Calibration
    from drivers.ftsensor.udp import RDTClient
    from recorder.transform import ForceChain

    tool = {
        "needle_axis": [0.0, 0.0, -1.0],
        "needle_length_mm": 40.0,
        "sensor_rotation_deg": [0.0, 0.0, 0.0],
        "mass_kg": 0.012,
        "com_mm": [0.0, 0.0, -18.0],
    }
    datagrams = [
        codec.pack_record(i + 1, i, 0, (1000 + i, -2000, 300000, 12, -34, 56)) for i in range(n)
    ]
    rows = []
    cases = [
        (f"receive path{' + safety listener' if li else ''}, {rate} Hz stream", rate, li)
        for rate in (500, 7000)
        for li in (False, True)
    ]
    for label, rate, with_listener in cases:
        client = RDTClient(
            "127.0.0.1", 9, calibration=Calibration(1e6, 1e6), queue_size=n + 16, rate_hz=rate
        )
        step = int(1e9 / rate)
        if with_listener:
            chain = ForceChain.from_tool(tool)
            chain.set_pose((0, 0, 0, 1.0, 2.0, 3.0))
            tripped = []

            def safety(s, chain=chain, tripped=tripped):
                chain.process_one(s.wrench)
                if chain.tip_force_magnitude() > 1.5:
                    tripped.append(s.ft_sequence)

            client.delivery.listeners.append(safety)
        t = time.monotonic_ns()
        t0 = time.perf_counter_ns()
        for i, d in enumerate(datagrams):
            client.handle_datagram(d, t + i * step)
        dt = time.perf_counter_ns() - t0
        assert client.counters["delivered"] == n
        client.close()
        rows.append(f"| {label} | {dt / n / 1000:.1f} |")
    chain = ForceChain.from_tool(tool)
    w = (0.1, 0.2, 0.3, 0.01, 0.02, 0.03)
    t0 = time.perf_counter_ns()
    for _ in range(n):
        chain.process_one(w)
        chain.tip_force_magnitude()
    per = (time.perf_counter_ns() - t0) / n / 1000
    rows.append(f"| ForceChain.process_one + magnitude alone | {per:.1f} |")
    return rows


def _held_rate(rate: float, duration: float) -> dict:
    from drivers.ftsensor import ForceSensor
    from mocks.netft import NetFTMock

    mock = NetFTMock(rate_hz=rate)
    ready = mock.start()
    host, port = ready["udp"].rsplit(":", 1)
    sensor = ForceSensor(host=host, udp_port=int(port), calibration_source="config", rate_hz=rate)
    out = []
    try:
        sensor.start()
        end = time.monotonic() + duration
        while time.monotonic() < end:
            time.sleep(0.05)
            out.extend(sensor.drain())
        sensor.stop()
        time.sleep(0.3)
        out.extend(sensor.drain())
        c = sensor.counters
    finally:
        sensor.close()
        mock.close()
    seq = np.array([x.rdt_sequence for x in out], dtype=np.int64)
    recv = np.array([x.t_recv_ns for x in out], dtype=np.int64)
    ok = (
        c["lost"] == 0
        and c["overflow"] == 0
        and c["duplicates"] == 0
        and c["out_of_order"] == 0
        and len(out) == mock.stats["sent_records"]
        and bool(np.all(np.diff(seq) == 1))
    )
    span = (out[-1].t_ns - out[0].t_ns) / 1e9 if len(out) > 1 else float("nan")
    return {
        "rate": rate,
        "sent": mock.stats["sent_records"],
        "received": len(out),
        "lost": c["lost"],
        "overflow": c["overflow"],
        "achieved": (len(out) - 1) / span if span > 0 else float("nan"),
        "late_ticks": mock.stats["late_ticks"],
        "max_gap_ms": float(np.diff(recv).max() / 1e6) if len(recv) > 1 else float("nan"),
        "ok": ok,
    }


def _dejitter(duration: float, hold_ms: float = 0.0) -> dict:
    import threading

    from drivers.ftsensor import ForceSensor
    from mocks.clock import DeviceClock
    from mocks.netft import NetFTMock

    truth = _Truth()
    clock = DeviceClock(offset_ns=1_500_000_000, drift_ppm=100.0, jitter_ns=1_000_000, seed=1)
    mock = NetFTMock(rate_hz=500.0, clock=clock, truth=truth)
    ready = mock.start()
    host, port = ready["udp"].rsplit(":", 1)
    sensor = ForceSensor(host=host, udp_port=int(port), calibration_source="config")
    out = []
    holds = [threading.Timer(at, mock.set_faults, kwargs={"hold_ms": hold_ms})
             for at in np.arange(2.5, duration - 0.5, 2.0)] if hold_ms else []  # fmt: skip
    try:
        sensor.start()
        for h in holds:
            h.start()
        end = time.monotonic() + duration
        while time.monotonic() < end:
            time.sleep(0.05)
            out.extend(sensor.drain())
        sensor.stop()
        time.sleep(0.1)
        out.extend(sensor.drain())
        stats = sensor.clock_stats()
    finally:
        for h in holds:
            h.cancel()
        sensor.close()
        mock.close()
    tail = out[1024:]
    err = np.array([x.t_ns - truth.sent[x.ft_sequence] for x in tail], float)
    raw = np.array([x.t_recv_ns - truth.sent[x.ft_sequence] for x in tail], float)
    return {
        "n": len(tail),
        "rms_us": float(np.sqrt(np.mean(err**2)) / 1e3),
        "mean_us": float(err.mean() / 1e3),
        "p99_us": float(np.percentile(np.abs(err), 99) / 1e3),
        "max_us": float(np.abs(err).max() / 1e3),
        "raw_rms_us": float(np.sqrt(np.mean((raw - raw.mean()) ** 2)) / 1e3),
        "raw_mean_us": float(raw.mean() / 1e3),
        "raw_max_ms": float(raw.max() / 1e6),
        "held": stats.get("held", 0),
        "rate_ppm": (2e6 / stats["rate_ns_per_count"] - 1) * 1e6,
        "fit_residual_us": stats["residual_rms_ns"] / 1e3,
    }


def run(args: argparse.Namespace) -> str:
    rates = [float(r) for r in args.rates.split(",")]
    lines = ["### Receive path, cost per record (µs, one core, no socket)", ""]
    lines += ["| path | µs/record |", "|---|---|", *_cost(args.records), ""]
    lines += [f"### Output rates held for {args.duration:g} s (realtime mode, loopback)", ""]
    lines += [
        "| rate Hz | sent | received | lost | overflow | achieved Hz | mock late ticks "
        "| max receive gap ms | no loss |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    best = None
    for rate in rates:
        r = _held_rate(rate, args.duration)
        lines.append(
            f"| {rate:g} | {r['sent']} | {r['received']} | {r['lost']} | {r['overflow']} "
            f"| {r['achieved']:.1f} | {r['late_ticks']} | {r['max_gap_ms']:.2f} "
            f"| {'yes' if r['ok'] else 'no'} |"
        )
        if r["ok"]:
            best = rate
    lines += ["", f"Highest rate held with no loss: **{best:g} Hz**" if best else
              "No rate was held without loss.", ""]  # fmt: skip
    d = _dejitter(args.jitter_duration)
    lines += [
        f"### De-jitter at 500 Hz, ±1 ms transport jitter, +100 ppm device drift "
        f"({args.jitter_duration:g} s, {d['n']} records after the first 1024)",
        "",
        "| | RMS µs | mean µs | p99 abs µs | max abs µs |",
        "|---|---|---|---|---|",
        f"| de-jittered t_ns − send time | {d['rms_us']:.1f} | {d['mean_us']:.1f} "
        f"| {d['p99_us']:.1f} | {d['max_us']:.1f} |",
        f"| raw t_recv_ns − send time (scatter about its mean) | {d['raw_rms_us']:.1f} "
        f"| {d['raw_mean_us']:.1f} | | |",
        "",
        f"Fitted drift {d['rate_ppm']:+.1f} ppm (true +100), fit residual RMS "
        f"{d['fit_residual_us']:.1f} µs; one sample period is 2000 µs.",
        "",
    ]
    h = _dejitter(args.jitter_duration, hold_ms=400.0)
    lines += [
        f"### De-jitter through receive stalls: the same, the link holding the datagrams 400 ms "
        f"every 2 s ({h['n']} records after the first 1024)",
        "",
        "| | RMS µs | mean µs | p99 abs µs | max abs µs |",
        "|---|---|---|---|---|",
        f"| de-jittered t_ns − send time | {h['rms_us']:.1f} | {h['mean_us']:.1f} "
        f"| {h['p99_us']:.1f} | {h['max_us']:.1f} |",
        "",
        f"Largest receive delay {h['raw_max_ms']:.1f} ms (the holds); fitted drift "
        f"{h['rate_ppm']:+.1f} ppm; refits that held the long-term rate: {h['held']}.",
    ]
    return "\n".join(lines)

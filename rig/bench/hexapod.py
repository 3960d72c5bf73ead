"""`rig bench hexapod`: GCS round trips through our driver and through PIPython, same mock, same
run; and how long stop_now() takes to put #24 at the controller while a query is pending (the
time the mock logs on receipt minus the time of the call).

The mock runs in its own process, as `rig mock` does: in-process, PIPython's busy-polling read
would hold the GIL against the mock's thread and measure the switch interval, not the link.
Both processes share CLOCK_MONOTONIC, so the mock's receive times compare with ours.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", type=int, default=2000, help="round trips per measurement")
    parser.add_argument("--stops", type=int, default=30, help="stop_now() calls to time")


def _times(fn, n: int, warmup: int = 50) -> np.ndarray:
    for i in range(warmup):
        fn(i)
    out = np.empty(n)
    for i in range(n):
        a = time.perf_counter_ns()
        fn(i)
        out[i] = time.perf_counter_ns() - a
    return out / 1e3


def _row(name: str, us: np.ndarray) -> str:
    p50, p99 = np.percentile(us, [50, 99])
    return f"| {name} | {p50:.0f} | {p99:.0f} | {len(us)} |"


def run(args: argparse.Namespace) -> str:
    from pipython import GCSDevice, pitools
    from pipython.pidevice.interfaces.pisocket import PISocket

    from drivers.hexapod import Hexapod

    load = os.getloadavg()[0]
    proc = subprocess.Popen(
        [sys.executable, "-c", "from rig.bench.hexapod import _serve; _serve()"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    port = json.loads(proc.stdout.readline())["port"]
    rows = []
    calls: list[int] = []
    try:
        hx = Hexapod(f"tcp://127.0.0.1:{port}", read_timeout_s=1.0)
        hx.connect()
        hx.reference(5)
        hx.servo(True)
        targets = [{"X": 0.001 * (i % 2), "Y": 0.5} for i in range(2)]
        rows.append(
            _row("ours: `position()` (POS? + ERR?)", _times(lambda i: hx.position(), args.n))
        )
        rows.append(
            _row("ours: `move()` (MOV + ERR?)", _times(lambda i: hx.move(targets[i % 2]), args.n))
        )

        gw = PISocket(host="127.0.0.1", port=port)
        gw.settimeout(2000)
        with GCSDevice(gateway=gw) as dev:
            pitools.startup(dev, refmodes=None)
            rows.append(
                _row("PIPython: `qPOS()` (POS? + ERR?)", _times(lambda i: dev.qPOS(), args.n))
            )
            rows.append(
                _row(
                    "PIPython: `MOV()` (MOV + ERR?)",
                    _times(lambda i: dev.MOV(targets[i % 2]), args.n),
                )
            )
        gw.close = lambda: None  # GCSDevice.__del__ closes again; PISocket would raise EBADF

        # stop_now() while another thread sits in a (silent, failed) query
        hx.client.read_timeout_s = 0.1
        for _ in range(args.stops):
            waiter = threading.Thread(target=_silent_query, args=(hx,))
            waiter.start()
            time.sleep(0.02)
            calls.append(time.monotonic_ns())
            hx.stop_now()
            waiter.join()
        hx.close()
    finally:
        log, _ = proc.communicate("quit\n", timeout=30)
    stops = [t for t, c in json.loads(log) if c == "#24"]
    lat = []
    for t_call in calls:  # the first #24 the mock received after each call
        lat.append((min(t for t in stops if t >= t_call) - t_call) / 1e3)
    stop_row = _row("`stop_now()` -> `#24` received at the mock, query pending", np.array(lat))
    header = "| path | p50 (µs) | p99 (µs) | n |\n|---|---:|---:|---:|"
    return (
        "GCS round trips against the C-887 mock (its own process) over loopback TCP: our "
        f"driver, then PIPython {_pipython_version()}, same mock and run:\n\n"
        + header
        + "\n"
        + "\n".join(rows)
        + "\n\nImmediate stop: time from the `stop_now()` call to the mock's receive timestamp "
        "of `#24` (host `monotonic_ns`), while another thread waits on a query:\n\n"
        + header
        + "\n"
        + stop_row
        + f"\n\n1-minute load average at the start: {load:.2f} on {os.cpu_count()} cores "
        "(p99 on a shared machine is scheduling, not the protocol).\n"
    )


def _silent_query(hx) -> None:
    from drivers.hexapod import HexapodError

    try:
        hx.client.query(b"POS? Q\n")  # an invalid axis: the controller stays silent
    except HexapodError:
        pass


def _pipython_version() -> str:
    from importlib.metadata import version

    return version("pipython")


def _serve() -> None:
    """The benchmark's mock process: port on stdout, then the command log when told to quit."""
    from mocks.hexapod import HexapodMock

    mock = HexapodMock(serial=False, reference_time_s=0.01, velocity=50.0)
    mock.start()
    print(json.dumps({"port": mock.port}), flush=True)
    sys.stdin.readline()
    mock.close()
    print(json.dumps(mock.command_log), flush=True)

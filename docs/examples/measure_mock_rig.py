"""What the `mock_rig` fixture costs: its start and stop times, and the CPU of the mock rig's
threads and of its OCT render child while a Net F/T client and an OCT client take the streams
at full rate (500 Hz wrenches, 60 Hz volumes).

    .venv/bin/python docs/examples/measure_mock_rig.py [--seconds 10] [--light]

--light: the OCT at a quarter of its depth (32 x 32 x 108), the override
`{"oct": {"shape": [32, 32, 108]}}` (tests/_session_helpers.LIGHT_OCT). CPU is read from
/proc (utime + stime per thread, and of the render child), so it runs on Linux only.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path

from drivers.ftsensor import ForceSensor
from drivers.oct import StreamGrabber
from rig.testing import start_mock_rig

TICK = os.sysconf("SC_CLK_TCK")
MOCK_THREADS = ("world", "hexapod-mock", "netft-mock", "oct-mock", "truth-flush")


def cpu_s(path: str) -> float:
    """utime + stime of a /proc stat file, in seconds."""
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def children() -> list[int]:
    me, out = os.getpid(), []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1]) == me:
                    out.append(int(entry))
            except (OSError, ValueError):
                pass
    return out


def snapshot() -> dict[str, float]:
    """CPU seconds so far: each mock thread (by name), the clients' threads together, each
    child process."""
    out: dict[str, float] = {}
    for t in threading.enumerate():
        try:
            used = cpu_s(f"/proc/self/task/{t.native_id}/stat")
        except (OSError, TypeError):
            continue
        name = t.name if t.name.startswith(MOCK_THREADS) else "clients and main"
        out[name] = out.get(name, 0.0) + used
    for pid in children():
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            what = next((x.decode() for x in argv if x.startswith(b"mocks.")), argv[0].decode())
            out[f"child {what}"] = out.get(f"child {what}", 0.0) + cpu_s(f"/proc/{pid}/stat")
        except OSError:
            pass
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--light", action="store_true", help="OCT at 32 x 32 x 108")
    a = ap.parse_args()
    overrides = {"oct": {"shape": [32, 32, 108]}} if a.light else None
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rig = start_mock_rig(tmp, overrides=overrides)  # what the fixture does before the test
        started = time.perf_counter() - t0
        cfg = rig.config()
        ft, oc = cfg["ftsensor"], cfg["oct"]
        sensor = ForceSensor(
            host=ft["host"], udp_port=ft["udp_port"], tcp_port=ft["tcp_port"],
            http_port=ft["http_port"], rate_hz=ft["rate_hz"],
        )  # fmt: skip
        grabber = StreamGrabber(oc["url"], shape=tuple(oc["shape"]), rate_hz=oc["rate_hz"])
        sensor.start()
        grabber.start()
        time.sleep(1.0)  # let both streams settle before the window is measured
        before, w0 = snapshot(), time.perf_counter()
        time.sleep(a.seconds)
        after, wall = snapshot(), time.perf_counter() - w0
        sensor.close()
        grabber.close()
        t1 = time.perf_counter()
        rig.close()  # what the fixture does after the test
        stopped = time.perf_counter() - t1
    shape = "x".join(map(str, oc["shape"]))
    print(f"mock_rig start {started:.2f} s, stop {stopped:.2f} s; OCT {shape}; window {wall:.1f} s")
    total = 0.0
    for name in sorted(after):
        pct = 100 * (after[name] - before.get(name, 0.0)) / wall
        if name != "clients and main":
            total += pct
        print(f"  {name:28s} {pct:5.1f} % of a core")
    print(f"  {'the mock rig, all of it':28s} {total:5.1f} % of a core")


if __name__ == "__main__":
    main()

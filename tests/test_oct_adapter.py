"""The reference OCT adapter (drivers/oct/adapter.py) against the rig's real StreamGrabber, through
loopback sockets: what a lab's source returns is what the rig receives, a refusal is a named gap,
a slow or changing client never holds up the acquisition, and every volume is accounted for."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.oct import StreamGrabber
from drivers.oct.adapter import MAX_SOURCE_ERRORS, AdapterError, OCTAdapter, load_source
from drivers.oct.protocol import Decoder

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("no_threads_left")]

SHAPE = (8, 8, 64)
ROOT = Path(__file__).resolve().parents[1]


def volume_of(index: int, shape=SHAPE, dtype=np.uint16) -> np.ndarray:
    """A volume that says which frame it is: every voxel a function of the index."""
    return (np.arange(np.prod(shape)).reshape(shape) + 7 * index).astype(dtype)


class PacedSource:
    """The lab's callable: waits for a client (so the test sees every frame it makes), then one
    volume per period; `bad` maps a frame number to what to return instead."""

    def __init__(self, adapter_ref: list, rate_hz: float = 60.0, n: int | None = None, bad=None):
        self.adapter_ref, self.period_ns, self.n = adapter_ref, int(1e9 / rate_hz), n
        self.bad = bad or {}
        self.k = 0
        self.t0: int | None = None
        self.starts: dict[int, int] = {}
        self.done = threading.Event()

    def __call__(self):
        adapter = self.adapter_ref[0]
        while adapter.stats["connections"] == 0 or (self.n is not None and self.k >= self.n):
            if self.n is not None and self.k >= self.n:
                self.done.set()
            if adapter.wait(0.01):
                raise RuntimeError("adapter closed")
        if self.t0 is None:
            self.t0 = time.monotonic_ns()
        k, self.k = self.k, self.k + 1
        t_start = self.t0 + k * self.period_ns
        left = t_start + self.period_ns - time.monotonic_ns()
        if left > 0:
            time.sleep(left / 1e9)  # the device acquiring: the volume exists one period later
        self.starts[k] = t_start
        if k in self.bad:
            return self.bad[k]
        return volume_of(k), t_start


@pytest.fixture
def served():
    """served(source_factory, **kw) -> (adapter, grabber, source); both closed afterwards."""
    opened = []

    def make(factory=PacedSource, shape=SHAPE, dtype="uint16", **kw):
        ref: list = []
        source = factory(ref, **kw)
        adapter = OCTAdapter(source, shape, dtype, host="127.0.0.1", port=0, log=logs.append)
        ref.append(adapter)
        url = adapter.start()
        opened.append(adapter)
        grabber = StreamGrabber(url, shape=shape, rate_hz=60.0, dtype=dtype)
        opened.append(grabber)
        return adapter, grabber, source

    logs: list[str] = []
    make.logs = logs
    yield make
    for obj in reversed(opened):
        obj.close()


def collect(grabber: StreamGrabber, n: int, timeout_s: float = 20.0) -> list:
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        v = grabber.get(timeout=0.1)
        if v is not None:
            out.append(v)
    assert len(out) == n, f"{len(out)} of {n} volumes; counters {grabber.counters}"
    return out


def test_what_the_source_returns_is_what_the_grabber_receives_frame_for_frame(served):
    adapter, grabber, source = served()
    grabber.start()
    vols = collect(grabber, 30)
    assert [v.frame_index for v in vols] == list(range(30))
    for v in vols:
        np.testing.assert_array_equal(v.data, volume_of(v.frame_index))
        assert v.t_device_ns == source.starts[v.frame_index]
    c = grabber.counters
    assert (c["dropped"], c["corrupted"]) == (0, 0)
    assert adapter.stats["refused"] == adapter.stats["overrun"] == 0


def test_a_volume_of_another_shape_or_dtype_is_refused_named_counted_and_a_gap(served):
    bad = {
        5: (np.zeros((8, 8, 63), np.uint16), 0),
        9: (np.zeros(SHAPE, np.float32), 0),
        12: (volume_of(12), 1.5e9),  # a float time: not integer nanoseconds
        14: "not a tuple",
    }
    adapter, grabber, _ = served(bad=bad)
    grabber.start()
    vols = collect(grabber, 20 - len(bad))
    got = [v.frame_index for v in vols]
    assert got == [k for k in range(20) if k not in bad]
    assert adapter.stats["refused"] == 4
    assert grabber.counters["dropped"] == 4  # the grabber sees each refusal as a missing index
    log = "\n".join(served.logs)
    assert "volume 5 refused: volume shape (8, 8, 63), configured (8, 8, 64)" in log
    assert "volume 9 refused: volume dtype float32, configured uint16" in log
    assert "volume 12 refused: t_start_ns = 1500000000.0: must be integer nanoseconds" in log
    assert "volume 14 refused: returned str, not (volume, t_start_ns[, frame_index])" in log


def test_the_devices_own_frame_counter_is_sent_as_it_is(served):
    class Counted(PacedSource):
        def __call__(self):
            vol, t = super().__call__()
            return vol, t, 1000 + 2 * (self.k - 1)  # a device that counts every other scan

    adapter, grabber, _ = served(Counted)
    grabber.start()
    vols = collect(grabber, 5)
    assert [v.frame_index for v in vols] == [1000, 1002, 1004, 1006, 1008]
    assert grabber.counters["dropped"] == 4  # the skipped indices are gaps to the rig


def test_a_client_that_stops_reading_never_holds_up_the_acquisition(served):
    """A client connects and reads nothing: the source is still called as fast as it returns,
    the oldest queued frames are dropped (overrun), the stuck client is dropped after the send
    timeout, and every acquired volume is accounted for."""
    big = (64, 64, 128)  # 1 MiB a frame: the kernel buffers fill within a few frames
    n = 200

    class Fast(PacedSource):
        def __call__(self):
            adapter = self.adapter_ref[0]
            while adapter.stats["connections"] == 0 or self.k >= n:
                if self.k >= n:
                    self.done.set()
                if adapter.wait(0.01):
                    raise RuntimeError("adapter closed")
            self.k += 1
            return np.zeros(big, np.uint16), time.monotonic_ns()

    adapter, _, source = served(Fast, shape=big)
    stuck = socket.create_connection(("127.0.0.1", adapter.port))
    stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        assert source.done.wait(30), adapter.stats  # all 200 acquired while nothing was read
        deadline = time.monotonic() + 10
        while adapter.stats["disconnects"] == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        s = dict(adapter.stats)
    finally:
        stuck.close()
    assert s["acquired"] == n
    assert s["overrun"] > 0 and s["disconnects"] == 1 and s["send_errors"] == 1
    accounted = (s["sent"] + s["send_errors"] + s["overrun"] + s["discarded"] + s["no_client"]
                 + s["refused"])  # fmt: skip
    assert accounted + len(adapter._queue) == n, s


def test_a_reconnecting_client_starts_at_a_frame_boundary_and_replaces_the_old_one(served):
    adapter, first, _ = served()
    first.start()
    collect(first, 5)
    raw = socket.create_connection(("127.0.0.1", adapter.port))  # takes the stream over
    raw.settimeout(5)
    deadline = time.monotonic() + 10
    while adapter.stats["connections"] < 2 and time.monotonic() < deadline:
        time.sleep(0.005)
    first.close()  # the replaced grabber would reconnect and take the stream back
    dec = Decoder(shape=SHAPE, dtype="uint16")
    frames = []
    try:
        while len(frames) < 5:
            chunk = raw.recv(1 << 16)
            assert chunk, f"the adapter closed the new connection; {adapter.stats}"
            frames += dec.feed(chunk)
    finally:
        raw.close()
    assert (dec.corrupted, dec.skipped_bytes, dec.rejects) == (0, 0, {})  # whole frames only
    idx = [f.frame_index for f in frames]
    assert idx == list(range(idx[0], idx[0] + len(idx))) and idx[0] >= 5
    for f in frames:
        np.testing.assert_array_equal(f.data, volume_of(f.frame_index))
    assert adapter.stats["connections"] == 2


def test_a_source_that_keeps_raising_ends_the_adapter_naming_the_error(served):
    class Failing(PacedSource):
        def __call__(self):
            raise OSError("scan head not ready")

    adapter, _, _ = served(Failing)
    assert adapter.wait(10)
    assert adapter.stats["source_errors"] == MAX_SOURCE_ERRORS
    assert "scan head not ready" in adapter.error
    assert any("stopping: the source failed 10 times in a row" in line for line in served.logs)


def test_a_source_spec_that_does_not_resolve_is_a_clear_error(tmp_path):
    with pytest.raises(AdapterError, match="must be MODULE:FUNCTION"):
        load_source("no_colon_here")
    with pytest.raises(AdapterError, match="no file"):
        load_source(str(tmp_path / "missing.py") + ":f")
    with pytest.raises(AdapterError, match="module 'no_such_module_xyz' not found"):
        load_source("no_such_module_xyz:f")
    (tmp_path / "src.py").write_text("value = 3\n")
    with pytest.raises(AdapterError, match="has no callable 'value'"):
        load_source(f"{tmp_path / 'src.py'}:value")


def test_the_adapter_loads_nothing_but_numpy_and_the_standard_library():
    """It has to run on the OCT computer's Python with numpy alone."""
    code = (
        "import sys, drivers.oct.adapter\n"
        "std = sys.stdlib_module_names\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} - std - {'numpy', 'drivers'}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, check=True).stdout.strip()  # fmt: skip
    extra = [m for m in eval(out) if not m.startswith("_")]  # noqa: S307 - our own print
    assert extra == [], extra


def test_rig_oct_adapter_serves_the_example_source_and_exits_130_on_ctrl_c():
    cmd = [sys.executable, "-m", "rig.cli", "oct-adapter", "--source",
           "docs/examples/oct_source.py:next_volume", "--listen", "tcp://127.0.0.1:0",
           "--stats-every", "0"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)  # fmt: skip
    grabber = None
    try:
        line = proc.stdout.readline()
        assert "serving 32x32x430 uint16 volumes of docs/examples/oct_source.py" in line, line
        url = line.rsplit(" on ", 1)[1].strip()
        grabber = StreamGrabber(url, shape=(32, 32, 430), rate_hz=60.0)
        grabber.start()
        vols = collect(grabber, 10)
        assert np.all(np.diff([v.frame_index for v in vols]) == 1)
        assert vols[-1].data.max() == 60000  # the example's surface line
        proc.send_signal(signal.SIGINT)
        code = proc.wait(20)
    finally:
        if grabber is not None:
            grabber.close()
        if proc.poll() is None:
            proc.kill()
    rest = proc.stdout.read()
    assert code == 130, rest
    assert "oct-adapter: acquired" in rest and "sent" in rest


def test_rig_oct_adapter_with_a_bad_option_exits_2_naming_it():
    for args, says in (
        (["--source", "x:y", "--listen", "http://127.0.0.1:1"], "--listen 'http://127.0.0.1:1'"),
        (["--source", "docs/examples/oct_source.py:next_volume", "--shape", "32,a"], "--shape"),
        (["--source", "docs/examples/oct_source.py:nope"], "has no callable 'nope'"),
    ):
        r = subprocess.run([sys.executable, "-m", "rig.cli", "oct-adapter", *args], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert says in r.stderr + r.stdout, (args, r.stderr)
        assert "Traceback" not in r.stderr

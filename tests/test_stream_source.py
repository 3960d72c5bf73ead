"""The stream-source contract (drivers.source.StreamSource), the same for every source.

Iterating an unstarted source starts it (never an empty iteration), a closed one raises; the
declared overflow policy is kept and counted; a listener's exception is counted and never stops
the producer; every source shows the same common counter names.
"""

from __future__ import annotations

import threading
import time
import uuid

import numpy as np
import pytest

from drivers.ftsensor import codec
from drivers.ftsensor.calibration import Calibration
from drivers.ftsensor.can_client import CANClient
from drivers.ftsensor.sensor import ForceSensor
from drivers.ftsensor.udp import RDTClient
from drivers.oct.grabber import FrameGrabber, Volume
from drivers.oct.replay import ReplayGrabber
from drivers.oct.stream import StreamGrabber
from drivers.source import COMMON_COUNTERS, OVERFLOW_POLICIES, SourceError, StreamSource
from mocks.oct import OCTMock

SMALL = (8, 8, 16)
CAL = Calibration(1e6, 1e6)


class Counting(StreamSource):
    """The smallest source: a producer thread that delivers 0, 1, ... n-1, then ends."""

    def __init__(self, n: int = 20, queue_size: int = 100, overflow: str = "drop_newest"):
        super().__init__(name="counting", queue_size=queue_size, overflow=overflow)
        self.total = n
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()

    def _start_source(self) -> None:
        self._halt.clear()
        self._thread = threading.Thread(target=self._produce, daemon=True)
        self._thread.start()

    def _produce(self) -> None:
        for i in range(self.total):
            if self._halt.is_set():
                return
            self.n["received"] += 1
            self._deliver(i)

    def _stop_source(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(5)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()


class Vendor(FrameGrabber):
    """A vendor grabber as docs/oct-stream.md describes one: only its producer."""

    def __init__(self, n: int = 10, queue_size: int = 240, skip=()):
        super().__init__(queue_size)
        self.total = n
        self.skip = set(skip)

    def _produce(self) -> None:
        for i in range(self.total):
            if self._stop.is_set():
                return
            if i in self.skip:
                continue
            data = np.zeros(SMALL, np.uint16)
            data.flags.writeable = False
            self._track_index(i)
            t = time.monotonic_ns()
            self._deliver(Volume(i, t, t, t, data))


def _write_replay(path, n=12):
    import h5py

    with h5py.File(path, "w") as f:
        g = f.create_group("oct")
        g.create_dataset("volume", data=np.zeros((n, *SMALL), np.uint16))
        g.create_dataset("frame_index", data=np.arange(n, dtype=np.int64))
        g.create_dataset("t_ns", data=np.arange(n, dtype=np.int64) * 16_666_667)
    return path


@pytest.fixture
def oct_mock():
    m = OCTMock(shape=SMALL, seed=3)
    m.start()
    yield m
    m.close()


# -- iteration: an unstarted source starts, a closed one raises, never an empty iteration -------
def test_iterating_an_opened_but_unstarted_stream_grabber_yields_volumes(oct_mock):
    """The old failure: `with StreamGrabber(...) as g: for v in g` returned at once, empty."""
    with StreamGrabber(oct_mock.url, shape=SMALL) as g:
        assert not g.running
        got = []
        for v in g:
            got.append(v)
            if len(got) == 3:
                break
        assert g.running  # iteration started it
    assert [v.data.shape for v in got] == [SMALL] * 3
    assert got[1].frame_index > got[0].frame_index


def test_iterating_unstarted_sources_starts_them(tmp_path):
    with ReplayGrabber(_write_replay(tmp_path / "e.h5"), realtime=False) as g:
        assert [v.frame_index for v in g] == list(range(12))  # the whole file, then the end
    with Vendor(n=5) as g:
        assert [v.frame_index for v in g] == [0, 1, 2, 3, 4]
    with Counting(n=7) as s:
        assert list(s) == list(range(7))


def test_iterating_a_closed_source_raises_a_clear_error(tmp_path):
    for src in (Counting(), Vendor(), ReplayGrabber(_write_replay(tmp_path / "e.h5"))):
        with src:
            pass
        with pytest.raises(SourceError, match="after close"):
            next(iter(src))
        with pytest.raises(SourceError, match="after close"):
            src.open()


def test_a_stopped_source_yields_what_it_queued_then_ends():
    s = Counting(n=30)
    with s:
        s.start()
        deadline = time.monotonic() + 5
        while s.running and time.monotonic() < deadline:
            time.sleep(0.01)
        s.stop()
        assert list(s) == list(range(30))  # queued items stay readable after stop
        t0 = time.monotonic()
        assert s.get(timeout=5.0) is None  # nothing more can come: no wait for the timeout
        assert time.monotonic() - t0 < 1.0


# -- the overflow policy is declared, kept and counted --------------------------------------------
def test_invalid_overflow_policy_and_queue_size_are_refused():
    assert OVERFLOW_POLICIES == ("drop_newest", "drop_oldest")
    with pytest.raises(ValueError, match="overflow"):
        Counting(overflow="block")
    with pytest.raises(ValueError, match="queue_size"):
        Counting(queue_size=0)


@pytest.mark.parametrize(
    ("policy", "kept"), [("drop_newest", range(5)), ("drop_oldest", range(15, 20))]
)
def test_overflow_policy_keeps_what_it_declares_and_counts_the_rest(policy, kept):
    s = Counting(n=20, queue_size=5, overflow=policy)
    with s:
        s.start()
        deadline = time.monotonic() + 5
        while s.running and time.monotonic() < deadline:
            time.sleep(0.01)
        assert s.drain() == list(kept)
        c = s.counters
    assert c["received"] == 20 and c["overflow"] == 15
    assert c["delivered"] == (5 if policy == "drop_newest" else 20)


def test_net_ft_queue_drops_the_newest_and_counts_it():
    """Force records: a full queue refuses the new record (what is queued is never rewritten)."""
    c = RDTClient("127.0.0.1", 9, calibration=CAL, queue_size=4)
    try:
        assert c.overflow_policy == "drop_newest"
        for i in range(10):
            c.handle_datagram(
                codec.pack_record(i + 1, i, 0, (i, 0, 0, 0, 0, 0)), 10**9 + i * 2_000_000
            )
        assert [s.rdt_sequence for s in c.drain()] == [1, 2, 3, 4]
        n = c.counters
        assert (n["received"], n["delivered"], n["overflow"]) == (10, 4, 6)
    finally:
        c.close()


def test_grabber_queue_drops_the_oldest_and_counts_it():
    """Volumes: live consumers want the newest; the oldest goes."""
    g = Vendor(n=10, queue_size=3)
    with g:
        g.start()
        deadline = time.monotonic() + 5
        while g.running and time.monotonic() < deadline:
            time.sleep(0.01)
        assert g.overflow_policy == "drop_oldest"
        assert [v.frame_index for v in g.drain()] == [7, 8, 9]
        assert g.counters["overflow"] == 7 and g.counters["received"] == 10


# -- listener exceptions are counted, never kill the producer --------------------------------------
def test_a_failing_listener_is_counted_and_the_producer_goes_on():
    s = Counting(n=50)
    seen = []

    def bad(i):
        if i % 10 == 0:
            raise RuntimeError(f"listener bug at {i}")
        seen.append(i)

    s.add_listener(bad)
    s.add_listener(lambda i: None)
    with s:
        assert list(s) == list(range(50))  # every item still queued, in order
    assert s.counters["listener_errors"] == 5
    assert len(seen) == 45 and isinstance(s.listener_exceptions[-1], RuntimeError)


def test_a_failing_listener_never_stops_the_net_ft_receive_path():
    c = RDTClient("127.0.0.1", 9, calibration=CAL)
    later = []
    try:
        c.add_listener(lambda s: 1 / 0)
        c.add_listener(lambda s: later.append(s.rdt_sequence))  # runs after the failing one
        for i in range(5):
            c.handle_datagram(codec.pack_record(i + 1, i, 0, (0,) * 6), 10**9 + i * 2_000_000)
        assert later == [1, 2, 3, 4, 5] and len(c.drain()) == 5
        assert c.counters["listener_errors"] == 5
        assert isinstance(c.listener_exceptions[-1], ZeroDivisionError)
    finally:
        c.close()


def test_a_failing_listener_never_stops_a_grabber():
    g = Vendor(n=6)
    g.add_listener(lambda v: 1 / 0)
    with g:
        assert [v.frame_index for v in g] == list(range(6))
    assert g.counters["listener_errors"] == 6


def test_stall_and_fault_listeners_are_the_contracts():
    """A stall opens on the time since the last accepted item; a failing stall listener counts."""
    c = RDTClient("127.0.0.1", 9, calibration=CAL, rate_hz=500.0, stale_periods=5)
    got = []
    try:
        c.add_stall_listener(lambda info: got.append(info["kind"]))
        c.add_stall_listener(lambda info: 1 / 0)
        c.handle_datagram(codec.pack_record(1, 1, 0, (0,) * 6), 10**9)
        assert not c.check_stall(10**9 + 9_000_000)  # 4.5 periods: alive
        assert c.check_stall(10**9 + 10_000_000)  # 5 periods: a stall
        c.handle_datagram(codec.pack_record(2, 2, 0, (0,) * 6), 10**9 + 12_000_000)
        assert got == ["stall", "resumed"] and c.counters["stalls"] == 1
        assert c.counters["listener_errors"] == 2
    finally:
        c.close()


# -- one set of counter names ----------------------------------------------------------------------
def test_every_source_shows_the_common_counter_names(oct_mock, tmp_path):
    channel = f"names-{uuid.uuid4().hex[:8]}"
    sources = [
        Counting(),
        Vendor(),
        StreamGrabber(oct_mock.url, shape=SMALL),
        ReplayGrabber(_write_replay(tmp_path / "e.h5")),
        RDTClient("127.0.0.1", 9, calibration=CAL),
        CANClient(calibration=CAL, interface="virtual", channel=channel),
    ]
    sensor = ForceSensor("udp", host="127.0.0.1", udp_port=9, calibration=CAL)
    try:
        for src in sources:
            assert isinstance(src, StreamSource)
            c = src.counters
            assert set(COMMON_COUNTERS) <= set(c), (
                type(src).__name__,
                set(COMMON_COUNTERS) - set(c),
            )
            assert all(isinstance(v, int) for v in c.values()), type(src).__name__
        assert isinstance(sensor.source, StreamSource)
        assert set(COMMON_COUNTERS) <= set(sensor.counters)
        # today's names stay readable where the session and the benches read them
        assert {"lost", "duplicates", "out_of_order", "foreign", "sequence_faults"} <= set(
            sensor.counters
        )
        assert {
            "corrupted",
            "disconnects",
            "reconnects",
            "resets",
            "bytes",
            "late",
            "wrong_shape",
        } <= set(sources[2].counters)
    finally:
        sensor.close()
        for src in sources:
            src.close()


def test_counters_is_a_snapshot_dict():
    s = Counting(n=3)
    with s:
        list(s)
        snap = s.counters
        snap["received"] = -1
        assert s.counters["received"] == 3 and isinstance(snap, dict)

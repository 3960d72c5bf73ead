"""StreamGrabber against the OCT mock through real loopback sockets: rate, drops, corruption,
disconnects, overflow, and mid-acquisition times against the mock's truth."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from drivers.oct import OCTConnectionError, StreamGrabber
from drivers.oct.protocol import encode_frame
from mocks.clock import DeviceClock
from mocks.oct import OCTMock, Surface

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("no_threads_left")]


class Truth:
    """The oct_sent face of mocks.truth.TruthWriter, kept in memory."""

    def __init__(self):
        self.lock = threading.Lock()
        self.sent: dict[int, tuple[int, int]] = {}

    def oct_sent(self, t_send_ns: int, frame_index: int, t_mid_ns: int) -> None:
        with self.lock:
            self.sent[frame_index] = (t_send_ns, t_mid_ns)


@pytest.fixture
def truth():
    return Truth()


def drifting_clock() -> DeviceClock:
    return DeviceClock(offset_ns=-800_000_000, drift_ppm=-300.0, jitter_ns=1_000_000, seed=3)


@pytest.fixture
def mock(truth):
    m = OCTMock(clock=drifting_clock(), truth=truth, seed=1)
    m.start()
    yield m
    m.close()


SMALL = (16, 16, 64)


@pytest.fixture
def small_mock(truth):
    """Timing tests use small volumes: they judge the clock fit, not the machine's throughput,
    and on a loaded 2-core machine full volumes can make the mock itself send late."""
    m = OCTMock(clock=drifting_clock(), truth=truth, seed=1, shape=SMALL)
    m.start()
    yield m
    m.close()


@pytest.fixture
def grabber(mock):
    g = StreamGrabber(mock.url, reconnect_backoff_s=0.05, reconnect_max_s=0.2)
    yield g
    g.close()


def collect_until(g: StreamGrabber, stop, timeout_s: float = 10.0) -> list:
    """Volumes until stop(volumes) is true."""
    out = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = g.get(timeout=0.1)
        if v is not None:
            out.append(v)
            if stop(out):
                return out
    raise AssertionError(f"timed out after {len(out)} volumes; counters {g.counters}")


def test_two_seconds_at_60_hz_give_120_contiguous_volumes(grabber):
    grabber.start()
    first = grabber.get(timeout=3)
    assert first is not None
    end = first.t_recv_ns + 2_000_000_000
    vols = [first] + collect_until(grabber, lambda vs: vs[-1].t_recv_ns >= end)
    vols = [v for v in vols if v.t_recv_ns < end]
    assert 119 <= len(vols) <= 121
    idx = np.array([v.frame_index for v in vols])
    assert np.all(np.diff(idx) == 1)
    assert grabber.counters["dropped"] == 0 and grabber.counters["corrupted"] == 0
    v = vols[-1]
    assert v.data.shape == (32, 32, 430) and v.data.dtype == np.uint16


def test_injected_drops_are_counted_exactly(grabber, mock):
    grabber.start()
    i = grabber.get(timeout=3).frame_index
    lost = {i + 10, i + 11, i + 20}
    mock.set_faults(drop_indices=lost)
    vols = collect_until(grabber, lambda vs: vs[-1].frame_index >= i + 30)
    got = {v.frame_index for v in vols}
    assert set(range(i + 1, i + 31)) - got == lost
    assert grabber.counters["dropped"] == 3 == mock.stats["dropped"]
    kinds = [e[1] for e in grabber.events]
    assert kinds.count("gap") == 2


@pytest.mark.parametrize("fault", ["corrupt_payload", "corrupt_header"])
def test_corrupted_frame_is_rejected_and_the_next_one_read(grabber, mock, fault):
    grabber.start()
    i = grabber.get(timeout=3).frame_index
    mock.set_faults(**{fault: 1})
    vols = collect_until(grabber, lambda vs: vs[-1].frame_index >= i + 5)
    assert grabber.counters["corrupted"] == 1
    missing = set(range(i + 1, i + 6)) - {v.frame_index for v in vols}
    assert len(missing) == 1  # only the corrupted frame is lost; the one after it is read
    assert grabber.counters["dropped"] == 1  # a rejected frame leaves a gap like any lost frame
    assert any(e[1] == "corrupted" for e in grabber.events)


def test_a_frozen_picture_from_the_mock_is_counted_and_each_repeat_flagged(grabber, mock):
    """The mock repeats one payload under fresh headers (issue #21): every frame passes its
    header and CRC checks, and only the grabber's repeat check tells the picture froze."""
    grabber.start()
    first = grabber.get(timeout=3)
    assert first is not None
    mock.set_faults(freeze=20)
    done = collect_until(grabber, lambda vs: vs[-1].repeated == 0 and any(v.repeated for v in vs))
    vols = [first, *done]
    runs = [v.repeated for v in vols]
    start = runs.index(1)
    assert start >= 1 and runs[start - 1] == 0 and runs[start:] == [*range(1, 21), 0]
    frozen = vols[start - 1 : start + 20]
    assert all(np.array_equal(v.data, frozen[0].data) for v in frozen)
    assert not np.array_equal(vols[start + 20].data, frozen[0].data)
    idx = [v.frame_index for v in frozen]
    assert idx == list(range(idx[0], idx[0] + 21))  # fresh headers: a stream in good health
    assert grabber.counters["repeated"] == 20 == mock.stats["frozen"]
    assert grabber.counters["corrupted"] == 0
    assert [k for _, k, _ in grabber.events].count("repeated") == 2  # the run's start and end


def test_disconnect_is_reported_and_recovered(grabber, mock):
    events = []
    grabber.add_event_listener(lambda kind, detail: events.append((kind, detail)))
    grabber.start()
    i = grabber.get(timeout=3).frame_index
    mock.set_faults(disconnect=True)
    vols = collect_until(grabber, lambda vs: grabber.counters["reconnects"] >= 1 and len(vs) > 10)
    c = grabber.counters
    assert c["disconnects"] == 1 and c["reconnects"] == 1 and c["corrupted"] == 0
    kinds = [k for k, _ in events]
    assert kinds.index("disconnected") < kinds.index("reconnected")
    detail = dict(events)["disconnected"]
    assert mock.url in detail and "partial frame discarded" in detail
    idx = [v.frame_index for v in vols]
    assert idx == sorted(idx) and idx[0] >= i + 1
    lost = idx[-1] - i - len(vols)
    assert c["dropped"] == lost >= 1  # the half-sent frame and those sent while disconnected
    assert grabber.connected


def test_mid_acquisition_times_match_the_mocks_truth_with_jitter_and_drift(small_mock, truth):
    with StreamGrabber(small_mock.url, shape=SMALL) as g:
        g.start()
        vols = collect_until(g, lambda vs: len(vs) >= 100)
    time.sleep(0.1)  # the mock writes a frame's truth row once its send has returned
    with truth.lock:
        err = np.array([v.t_ns - truth.sent[v.frame_index][1] for v in vols[40:]]) / 1e6
        recv_err = np.array([v.t_recv_ns - truth.sent[v.frame_index][1] for v in vols[40:]]) / 1e6
    period_ms = 1000 / 60
    assert abs(np.median(err)) < 3.0
    assert np.max(np.abs(err)) < period_ms / 2
    assert np.std(err) < np.std(recv_err)  # the fit removes transport jitter
    assert np.min(recv_err) >= period_ms / 2 - 0.01  # nothing arrives before its window ended


def test_a_stalls_late_burst_does_not_bend_the_clock_fit(small_mock, truth):
    with StreamGrabber(small_mock.url, shape=SMALL) as g:
        g.start()
        collect_until(g, lambda vs: len(vs) >= 60)
        small_mock.set_faults(stall_s=0.3)
        vols = collect_until(g, lambda vs: len(vs) >= 60)
    time.sleep(0.1)
    with truth.lock:
        err = np.array([v.t_ns - truth.sent[v.frame_index][1] for v in vols]) / 1e6
    assert small_mock.stats["stalls"] == 1
    assert g.counters["late"] >= 10  # the backlog went out late and was not fitted
    assert g.counters["dropped"] == 0
    assert np.max(np.abs(err)) < 1000 / 60 / 2  # late frames too get their true time


def test_latency_offset_shifts_volume_times_by_exactly_that(small_mock, truth):
    offset = 20_000_000
    with StreamGrabber(small_mock.url, shape=SMALL, latency_offset_ns=offset) as g:
        g.start()
        vols = collect_until(g, lambda vs: len(vs) >= 60)
    time.sleep(0.1)
    with truth.lock:
        err = np.array([v.t_ns - truth.sent[v.frame_index][1] for v in vols[40:]]) / 1e6
    assert abs(np.median(err) - offset / 1e6) < 3.0


def test_full_queue_drops_the_oldest_and_counts_it(mock):
    with StreamGrabber(mock.url, queue_size=4) as g:
        g.start()
        deadline = time.monotonic() + 5
        while g.counters["received"] < 12 and time.monotonic() < deadline:
            time.sleep(0.05)
        g.stop()
        left = g.drain()
    assert len(left) == 4
    assert g.counters["overflow"] == g.counters["received"] - 4
    idx = [v.frame_index for v in left]
    assert idx == list(range(idx[0], idx[0] + 4))


def test_listener_runs_for_every_volume_and_a_failing_one_does_not_stop_the_stream(mock):
    seen = []

    def bad(v):
        raise RuntimeError("listener bug")

    with StreamGrabber(mock.url) as g:
        g.add_listener(lambda v: seen.append((v.frame_index, threading.current_thread().name)))
        g.add_listener(bad)
        g.start()
        vols = collect_until(g, lambda vs: len(vs) >= 10)
    assert [i for i, _ in seen[:10]] == [v.frame_index for v in vols]
    assert {name for _, name in seen} == {"StreamGrabber"}
    assert g.counters["listener_errors"] >= 10


def test_open_with_nobody_listening_names_the_url():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    g = StreamGrabber(f"tcp://127.0.0.1:{port}", connect_timeout_s=0.5)
    with pytest.raises(OCTConnectionError, match=f"tcp://127.0.0.1:{port}"):
        g.open()
    g.close()


def test_volumes_show_the_surface_the_provider_gives(truth):
    depth = {"mm": 0.8}
    m = OCTMock(surface_provider=lambda t: Surface(surface_depth_mm=depth["mm"]), seed=2)
    m.start()
    try:
        with StreamGrabber(m.url) as g:
            g.start()
            a = collect_until(g, lambda vs: len(vs) >= 2)[-1]
            depth["mm"] = 2.0
            b = collect_until(g, lambda vs: len(vs) >= 4)[-1]
    finally:
        m.close()
    dz = 3.5 / 430
    assert abs(np.median(a.data.argmax(-1)) - 0.8 / dz) <= 1
    assert abs(np.median(b.data.argmax(-1)) - 2.0 / dz) <= 1


def test_url_must_be_tcp_host_port():
    with pytest.raises(ValueError, match="tcp://host:port"):
        StreamGrabber("udp://127.0.0.1:5")


def test_send_time_fit_forgets_a_late_start_and_ignores_late_bursts():
    from drivers.timing import SendTimeFit

    rng = np.random.default_rng(4)
    period = 16_666_667
    fit = SendTimeFit(gate_ns=period // 2)
    scale = 1 + 200e-6  # host ns per device ns
    errors = []
    for k in range(300):
        t_dev = 10**12 + k * period
        t_send = int(5 * 10**9 + (t_dev - 10**12) * scale)
        late = max(0, 200_000_000 - 20_000_000 * k) if k < 10 else 0  # a backlog at the start
        late += 150_000_000 if 150 <= k < 155 else 0  # and a stall later
        t_ns = fit.update(t_dev, t_send + late + int(rng.uniform(0, 2_000_000)))
        if k >= 60:
            errors.append(t_ns - t_send)
    assert fit.restarts >= 1 and fit.late >= 5
    assert np.max(np.abs(errors)) < 1_500_000
    assert fit.rate == pytest.approx(scale, abs=50e-6)


def test_receive_time_is_the_headers_arrival_not_the_end_of_the_transfer():
    """A frame grabber stamps a frame at its start: a slow transfer must not delay its time."""
    data = np.zeros(SMALL, np.uint16)
    frame = encode_frame(0, 123, data)
    srv = socket.create_server(("127.0.0.1", 0))
    sent = {}

    def serve():
        c, _ = srv.accept()
        with c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sent["head"] = time.monotonic_ns()
            c.sendall(frame[:60])
            time.sleep(0.2)
            sent["rest"] = time.monotonic_ns()
            c.sendall(frame[60:])
            time.sleep(0.3)

    t = threading.Thread(target=serve)
    t.start()
    try:
        with StreamGrabber(f"tcp://127.0.0.1:{srv.getsockname()[1]}", shape=SMALL) as g:
            g.start()
            v = g.get(timeout=3)
    finally:
        t.join()
        srv.close()
    assert v is not None and v.t_device_ns == 123
    assert sent["head"] <= v.t_recv_ns < sent["rest"]


def test_the_mock_takes_the_surface_at_mid_acquisition_only_once_that_time_has_passed(truth):
    asked = []

    def provider(t_ns):
        asked.append((t_ns, time.monotonic_ns()))
        return Surface()

    m = OCTMock(surface_provider=provider, truth=truth, shape=SMALL, clock=drifting_clock())
    m.start()
    try:
        with StreamGrabber(m.url, shape=SMALL) as g:
            g.start()
            collect_until(g, lambda vs: len(vs) >= 20)
    finally:
        m.close()
    with truth.lock:
        mids = {t_mid for _, t_mid in truth.sent.values()}
    assert len(asked) >= 20
    assert all(now >= t for t, now in asked)  # never a guess of the future
    assert mids <= {t for t, _ in asked}  # each sent frame shows the state at its own t_mid


def test_send_time_line_follows_the_few_on_time_frames_when_most_arrive_late():
    """A starved sender or receiver makes most frames late; the line stays on the on-time ones."""
    from drivers.timing import SendTimeFit

    rng = np.random.default_rng(5)
    period = 16_666_667
    fit = SendTimeFit(gate_ns=period // 2)
    scale = 1 - 100e-6
    errors = []
    for k in range(900):
        t_dev = 7 * 10**12 + k * period
        t_send = int(3 * 10**9 + (t_dev - 7 * 10**12) * scale)
        late = int(rng.exponential(2e6))  # a busy process: ms of lateness, rarely almost none
        t_ns = fit.update(t_dev, t_send + late)
        if k >= 300:
            errors.append(t_ns - t_send)
    errors = np.array(errors)
    # within 0.1 ms of the send (a quantile of the residuals would sit ~0.05 ms up, its mean 2 ms)
    assert np.all(errors >= -30_000) and np.all(errors < 100_000), (errors.min(), errors.max())
    assert abs(np.mean(errors)) < 30_000
    assert fit.rate == pytest.approx(scale, abs=5e-6)

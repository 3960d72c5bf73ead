"""A hostile network and a broken box cannot blind the force limit.

Everything goes through the real wire: the mock Net F/T streams over UDP on 127.0.0.1 and serves
its calibration over HTTP and TCP; a spoofer is a plain UDP socket on another port (or another
loopback address on the box's own port). Spoofed records must never reach the listeners (where
the force limit lives), an implausible rdt_sequence from the box itself is a fault (repeated: a
stop) that never takes the stream over, rejected datagrams never keep the stall check quiet, and a
NaN, infinite or implausible calibration is refused before anything moves.
"""

from __future__ import annotations

import math
import random
import socket
import threading
import time
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from drivers.ftsensor import Calibration, ForceSensor, FTSensorError, codec
from drivers.ftsensor.udp import RDTClient
from mocks.netft import NetFTMock
from mocks.truth import open_truth
from recorder import open_experiment
from recorder.transform import ForceChain, GravityCompensation, ToolTransform
from rig import safety
from rig.safety import ForceLimitMonitor, StopLatch
from tests._ftsensor_helpers import (
    endpoint,
    netft_rig,  # noqa: F401  (the `rig` fixture)
    sensor_for,
)
from tests._session_helpers import FAST, ChildMockRig, merged, run_session

pytestmark = pytest.mark.timeout(120)


class Spoofer:
    """A UDP socket that is not the box, sending to the client's socket."""

    def __init__(self, target: tuple[str, int], host: str = "127.0.0.1", port: int = 0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.target = target
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, payload: bytes) -> None:
        self.sock.sendto(payload, self.target)
        self.sent += 1

    def run(self, rate_hz: float, payload_for) -> Spoofer:
        """Send payload_for(i) at rate_hz (deadline-scheduled) in a thread until close()."""

        def loop() -> None:
            period = 1.0 / rate_hz
            t = time.monotonic()
            i = 0
            while not self._stop.is_set():
                self.send(payload_for(i))
                i += 1
                t += period
                left = t - time.monotonic()
                if left > 0:
                    self._stop.wait(left)

        self._thread = threading.Thread(target=loop, name="spoofer", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.sock.close()

    def __enter__(self) -> Spoofer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_for(cond, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _chain() -> ForceChain:
    return ForceChain(
        ToolTransform(np.eye(3), (0.0, 0.0, 0.0)), GravityCompensation(0.0, (0, 0, 0))
    )


# --- spoofed datagrams --------------------------------------------------------------------


def test_spoofed_records_from_another_source_never_reach_the_client(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=500.0)
    box = endpoint(ready["udp"])
    s = sensor(mock, ready)
    seen: list[tuple[int, tuple]] = []
    s.add_listener(lambda x: seen.append((x.rdt_sequence, x.counts)))
    s.start()
    time.sleep(0.1)
    zero = (0,) * 6
    # 127.0.0.1 on another port, and another loopback address on the box's own port
    with Spoofer(s.local_address) as a, Spoofer(s.local_address, "127.0.0.2", box[1]) as b:
        for i in range(250):  # 0.5 s at 500 Hz, far ahead of the real stream
            a.send(codec.pack_record(100_000 + i, 1, 0, zero))
            b.send(codec.pack_record(200_000 + i, 1, 0, zero))
            time.sleep(0.002)
        sent = a.sent + b.sent
    # the real stream goes on: wait for its records (a loaded host delivers them late), not a
    # fixed time
    deadline = time.monotonic() + 10.0
    while len(seen) <= 300 and time.monotonic() < deadline:
        time.sleep(0.01)
    s.stop()
    time.sleep(0.05)
    rdt = [r for r, _ in seen]
    assert len(rdt) > 300
    assert rdt == list(range(1, len(rdt) + 1))  # the real stream, whole and in order
    assert all(r < 100_000 for r in rdt)
    c = s.counters
    assert sent == 500 and c["foreign"] == 0  # the connected socket: the kernel dropped them
    # a start retried on a loaded host restarts the box's stream: its re-sent records are
    # duplicates (dropped, counted), from the box itself; none otherwise
    assert c["duplicates"] == 0 or mock.stats["starts"] > 1, (c, mock.stats)
    assert (c["lost"], c["sequence_faults"]) == (0, 0)
    assert c["received"] == len(rdt)  # foreign datagrams are not "received" records


def test_the_socket_is_bound_to_the_interface_that_routes_to_the_box(rig):
    make, sensor = rig
    mock, ready = make(host="127.0.0.2", rate_hz=500.0)  # not "127.0.0.1"/"localhost"
    s = sensor(mock, ready)
    host, port = s.local_address
    assert host == "127.0.0.1" and port > 0  # the source address towards 127.0.0.2, never 0.0.0.0
    s.start()
    time.sleep(0.2)
    s.stop()
    out = s.drain()
    assert len(out) > 50 and s.counters["foreign"] == 0


def test_an_unresolvable_box_is_refused_naming_the_host():
    with pytest.raises(FTSensorError, match="no-such-box.invalid"):
        ForceSensor(host="no-such-box.invalid", calibration_source="config")


def test_a_flood_from_another_port_never_reaches_the_client_and_the_stream_loses_nothing(rig):
    """50,000 records from another port while the box streams (200k took the receive latency
    from 0.9 ms to 46 ms when Python read and dropped each one): the connected socket leaves
    them to the kernel, so none is read, none counted `foreign`, and every record the box sent
    is delivered in order."""
    make, sensor = rig
    mock, ready = make(rate_hz=500.0)
    s = sensor(mock, ready)
    seen: list[tuple[int, tuple]] = []
    s.add_listener(lambda x: seen.append((x.rdt_sequence, x.counts)))
    s.start()
    assert wait_for(lambda: len(seen) > 20)
    marker = (7777,) * 6
    with Spoofer(s.local_address) as flood:
        for i in range(50_000):
            flood.send(codec.pack_record(seen[-1][0] + 1 + i, i, 0, marker))
        n_after_flood = len(seen)
        assert wait_for(lambda: len(seen) > n_after_flood + 50)  # the stream goes on
    s.stop()
    assert wait_for(lambda: mock.stats["stops"] == 1)
    assert wait_for(lambda: s.counters["received"] == mock.stats["sent_records"])
    assert flood.sent == 50_000
    assert all(counts != marker for _, counts in seen)
    rdt = [r for r, _ in seen]
    assert rdt == list(range(1, mock.stats["sent_records"] + 1))  # every record, in order
    c = s.counters
    assert c["foreign"] == 0
    assert (c["lost"], c["malformed"], c["sequence_faults"], c["duplicates"]) == (0, 0, 0, 0)


def test_port_unreachable_from_a_vanished_box_is_counted_and_never_blinds_the_stall_check(rig):
    """A connected UDP socket reports the box's ICMP port-unreachable as ConnectionRefusedError
    on its next recv or send. A box that sends 10 records and closes its port, while commands
    keep going to it, keeps those errors coming faster than the 12.5 ms receive timeout: each
    one is counted `refused`, the stall 50 ms after the last record is still reported, and the
    same client streams again once a box answers on that port."""
    make, _ = rig
    box = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    box.bind(("127.0.0.1", 0))
    port = box.getsockname()[1]
    gone = threading.Event()

    def ten_records_then_close() -> None:
        try:
            _, client = box.recvfrom(64)  # the start request
            for k in range(1, 11):
                box.sendto(codec.pack_record(k, k, 0, (0,) * 6), client)
        finally:
            box.close()
            gone.set()

    threading.Thread(target=ten_records_then_close, daemon=True).start()
    s = ForceSensor(
        host="127.0.0.1", udp_port=port, calibration_source="config", stale_periods=25
    )  # 500 Hz: stale after 50 ms
    try:
        stalled = threading.Event()
        s.add_stall_listener(lambda e: e["kind"] == "stall" and stalled.set())
        seen: list[int] = []
        s.add_listener(lambda x: seen.append(x.rdt_sequence))
        s.start()
        assert gone.wait(2.0)
        deadline = time.monotonic() + 3.0
        while not stalled.is_set() and time.monotonic() < deadline:
            s.bias()  # each draws an ICMP port unreachable: a refusal about every millisecond
            stalled.wait(0.001)
        assert stalled.is_set()
        assert s.counters["refused"] > 0
        assert s._client._thread.is_alive()
        assert seen == list(range(1, 11))
        again, _ = make(udp_port=port, rate_hz=500.0)
        s.start()
        assert wait_for(lambda: len(seen) > 30)
        assert again.stats["starts"] >= 1 and s.counters["send_errors"] == 0
    finally:
        s.close()


# --- implausible sequence numbers from the box --------------------------------------------


@pytest.mark.parametrize("offset", [100_000, -10_000], ids=["ahead", "behind"])
def test_an_implausible_sequence_jump_from_the_box_is_a_fault_and_the_stream_goes_on(rig, offset):
    make, sensor = rig
    mock, ready = make(rate_hz=500.0)
    s = sensor(mock, ready)
    seen: list[int] = []
    s.add_listener(lambda x: seen.append(x.rdt_sequence))
    s.start()
    assert wait_for(lambda: len(seen) > 50)
    bogus = (seen[-1] + offset) & 0xFFFFFFFF
    mock.inject([(bogus, 1, 0, (0,) * 6)])  # from the box's own socket
    time.sleep(0.3)
    s.stop()
    time.sleep(0.05)
    assert len(seen) > 150
    assert bogus not in seen
    assert seen == list(range(1, len(seen) + 1))  # the real stream was never taken over
    c = s.counters
    assert c["sequence_faults"] == 1 and c["lost"] == 0
    # a start retried under load (no record within 0.1 s) restarts the box's rdt_sequence: the
    # records the first start had sent come again, dropped as duplicates (seen once, above)
    assert c["duplicates"] == 0 or mock.stats["starts"] > 1, (c, mock.stats["starts"])
    (f,) = s.faults
    assert f["kind"] == "sequence" and f["rdt_sequence"] == bogus and not f["stop"]
    assert ("ahead" if offset > 0 else "behind") in f["detail"]


def test_a_box_whose_sequence_jumps_for_good_trips_the_latch_then_the_stream_resyncs(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=500.0)
    s = sensor(mock, ready)
    stops: list[int] = []
    latch = StopLatch(lambda: stops.append(1))
    mon = ForceLimitMonitor(latch, 10.0, _chain())
    s.add_listener(mon)
    s.add_fault_listener(mon.on_stream_fault)
    seen: list[int] = []
    s.add_listener(lambda x: seen.append(x.rdt_sequence))
    s.start()
    assert wait_for(lambda: len(seen) > 50)
    mock.set_faults(rdt_jump=1_000_000)  # the box's counter jumps and stays there
    time.sleep(0.4)
    s.stop()
    time.sleep(0.05)
    assert latch.cause == safety.WRENCH_FAULT and stops == [1]
    assert "sequence" in latch.tripped.detail
    c = s.counters
    assert c["lost"] == 0  # a jump is never booked as a million lost records
    assert c["sequence_faults"] >= 3 and c["resyncs"] == 1
    jump = next(i for i in range(1, len(seen)) if seen[i] != seen[i - 1] + 1)
    assert seen[jump] > 1_000_000  # after the resync, the new stream is followed, in order
    assert np.all(np.diff(seen[jump:]) == 1) and len(seen) - jump > 100


# --- the stall check on accepted records ---------------------------------------------------


def test_a_stall_is_detected_while_rejected_datagrams_keep_arriving(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=500.0)
    s = sensor(mock, ready, stale_periods=25)  # 50 ms
    events: list[dict] = []
    s.add_stall_listener(events.append)
    s.start()
    time.sleep(0.2)
    rng = random.Random(1)
    garbage = [rng.randbytes(rng.choice([1, 7, 35, 37, 100])) for _ in range(64)]
    with Spoofer(s.local_address).run(1000.0, lambda i: garbage[i % 64]) as flood:
        time.sleep(0.1)
        mock.set_faults(stall_ms=400)  # the box goes quiet; the flood does not
        time.sleep(0.7)
    s.stop()
    assert flood.sent > 500
    assert [e["kind"] for e in events] == ["stall", "resumed"]
    assert 0.3e9 < events[1]["duration_ns"] < 0.6e9
    assert s.counters["foreign"] == 0  # dropped by the kernel: none of it was even read


# --- fuzz: random datagrams from random ports ----------------------------------------------


@pytest.fixture(scope="module")
def streaming():
    """A mock box streaming at 500 Hz into a client with a small queue; shared by the fuzz."""
    mock = NetFTMock(rate_hz=500.0)
    ready = mock.start()
    s = sensor_for(mock, ready, queue_size=64)
    seen: list[int] = []
    s.add_listener(lambda x: seen.append(x.rdt_sequence))
    s.start()
    wait_for(lambda: len(seen) > 20)
    yield s, endpoint(ready["udp"]), seen
    s.close()
    mock.close()


datagrams = st.lists(
    st.tuples(
        st.integers(0, 3),  # which spoofer socket
        st.one_of(
            st.binary(max_size=1500),
            st.binary(min_size=36, max_size=36),  # one record, random fields
            st.integers(1, 40).flatmap(lambda n: st.binary(min_size=36 * n, max_size=36 * n)),
        ),
    ),
    min_size=1,
    max_size=60,
)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    ports=st.lists(st.integers(20000, 60999), min_size=4, max_size=4, unique=True),
    on_box_port=st.booleans(),
    batch=datagrams,
)
def test_random_datagrams_from_random_ports_never_reach_the_client_and_stay_bounded(
    streaming, ports, on_box_port, batch
):
    s, box, seen = streaming
    before = s.counters
    n_seen = len(seen)
    socks = []
    try:
        for i, p in enumerate(ports):
            host, port = ("127.0.0.2", box[1]) if (on_box_port and i == 0) else ("127.0.0.1", p)
            try:
                socks.append(Spoofer(s.local_address, host, port))
            except OSError:  # that port is taken on this machine: any other one
                socks.append(Spoofer(s.local_address, host, 0))
        t0 = time.monotonic()
        for which, payload in batch:
            socks[which].send(payload)
        sent = sum(x.sent for x in socks)
        assert wait_for(lambda: len(seen) > n_seen + 5)  # the real stream is still delivered
        assert seen == list(range(seen[0], seen[0] + len(seen)))  # and none of the garbage
        assert time.monotonic() - t0 < 5.0  # bounded time
    finally:
        for x in socks:
            x.close()
    after = s.counters
    assert sent == len(batch) and after["foreign"] == before["foreign"]  # none even read
    for k in ("malformed", "sequence_faults", "duplicates", "out_of_order", "lost"):
        assert after[k] == before[k], k
    assert len(s._delivery._queue) <= 64  # bounded memory: the queue never grows past its size
    assert len(s._client.seq.missing) <= s._client.seq.history


@settings(max_examples=40, deadline=None)
@given(
    records=st.lists(
        st.tuples(
            st.integers(0, 2**32 - 1),
            st.integers(0, 2**32 - 1),
            # junk: a length that is no whole number of records (36 zero bytes are a record)
            st.binary(max_size=80).filter(lambda b: len(b) % codec.RECORD_SIZE),
        ),
        max_size=80,
    ),
    base=st.integers(0, 2**32 - 1),
)
def test_random_records_from_the_box_never_wedge_the_tracker(records, base):
    """Garbage that does come from the box (a broken box): counted, memory bounded, and a
    consistent stream afterwards is followed again within resync_after + history records, then
    every record of it (the tracker never gets stuck)."""
    c = RDTClient("127.0.0.1", 9, calibration=Calibration(1e6, 1e6), queue_size=32)
    try:
        t = 10**9
        for rdt, ft, junk in records:
            c.handle_datagram(codec.pack_record(rdt, ft, 0, (1, 2, 3, 4, 5, 6)), t)
            c.handle_datagram(junk, t)
            t += 2_000_000
        n = c.counters
        assert len(c.delivery._queue) <= 32 and len(c.seq.missing) <= c.seq.history
        assert n["received"] == len(records)
        assert n["delivered"] + n["overflow"] + n["duplicates"] + n["out_of_order"] + n[
            "sequence_faults"
        ] == len(records)  # every record accounted for
        got = []
        c.delivery.listeners.append(lambda x: got.append(x.rdt_sequence))
        n_feed = c.seq.resync_after + c.seq.history + 20
        for k in range(n_feed):
            c.handle_datagram(codec.pack_record((base + k) & 0xFFFFFFFF, k, 0, (0,) * 6), t)
            t += 2_000_000
        assert got[-20:] == [(base + k) & 0xFFFFFFFF for k in range(n_feed - 20, n_feed)]
        assert all(math.isfinite(v) for v in c.delivery.drain()[-1].wrench)
    finally:
        c.close()


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    values=st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=3),
    picks=st.lists(st.integers(0, 2), min_size=1, max_size=150),
    walk=st.lists(st.integers(-(2**31), 2**31 - 1), max_size=150),
)
@example(  # found by a random search: raised LinAlgError in the receive thread before
    values=[1139075617, 996647381],
    picks=[1, 1, 1, 1, 1, 1, 0, 1, 0, 0, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0, 1],
    walk=[],
)
def test_any_ft_sequence_from_the_box_leaves_every_record_delivered_and_sanely_timed(
    values, picks, walk
):
    """ft_sequence is the box's own counter, checked by nothing before the clock fit: a box
    whose counter repeats a few values in any order (which made the fit raise LinAlgError in
    the receive thread), then jumps by up to 2**31 a record, still has every record reach the
    listeners (the force limit's), each timed within 10 s before its receive time and never
    after it, with no warning raised."""
    steps = [values[i % len(values)] for i in picks]
    for w in walk:
        steps.append((steps[-1] + w) & 0xFFFFFFFF)
    c = RDTClient("127.0.0.1", 9, calibration=Calibration(1e6, 1e6), queue_size=32)
    seen: list = []
    c.delivery.listeners.append(seen.append)
    try:
        t = 10**9
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            for k, ft in enumerate(steps):
                c.handle_datagram(codec.pack_record(k + 1, ft, 0, (k, 0, 0, 0, 0, 0)), t)
                t += 2_000_000
        assert [s.counts[0] for s in seen] == list(range(len(steps)))
        assert all(-(10**10) <= s.t_ns - s.t_recv_ns <= 0 for s in seen)
    finally:
        c.close()


def test_a_clock_fit_that_fails_keeps_no_record_from_the_listeners():
    """Were the fit ever to raise, the record still reaches the force limit, timed by its
    receive time, and the failure is counted (`clock_errors`)."""
    c = RDTClient("127.0.0.1", 9, calibration=Calibration(1e6, 1e6), queue_size=32)
    seen: list = []
    c.delivery.listeners.append(seen.append)

    def broken(counter, t_recv_ns):
        raise np.linalg.LinAlgError("SVD did not converge in Linear Least Squares")

    try:
        c.clock.update = broken
        c.handle_datagram(codec.pack_record(1, 5, 0, (7, 0, 0, 0, 0, 0)), 123_456_789)
        assert [(s.counts[0], s.t_ns) for s in seen] == [(7, 123_456_789)]
        assert c.counters["clock_errors"] == 1
    finally:
        c.close()


# --- end to end: a spoofer during a mock session -------------------------------------------


def test_spoofed_zero_force_records_at_500hz_cannot_blind_the_force_limit(tmp_path):
    """The original defect: a replay of the rest reading, far ahead in rdt_sequence, from another
    port at 500 Hz, replaced the real stream; the limit never tripped and #24 never went out.
    The mock rig runs in its own process, as the devices do: in the session's interpreter its
    threads starved the session's once in a full suite run, which stopped for a stale stream
    before the spoofer started."""
    spoofers: list[Spoofer] = []

    def spoof(sess, plan) -> None:
        last: list = []
        sess.sensor.add_listener(last.append)
        assert wait_for(lambda: bool(last), 1.0)
        rest = last[-1]  # the reading at contact, under the contact threshold
        sp = Spoofer(sess.sensor.local_address).run(
            500.0,
            lambda i: codec.pack_record(rest.rdt_sequence + 100_000 + i, rest.ft_sequence + i,
                                        0, rest.counts),
        )  # fmt: skip
        spoofers.append(sp)

    rig = ChildMockRig(tmp_path)
    try:
        s = run_session(
            rig, tmp_path / "spoof", duration_s=8.0, on_start=spoof,
            overrides=merged(FAST, {"safety": {"force_limit_n": 0.25}}),
        )  # fmt: skip
    finally:
        for sp in spoofers:
            sp.close()
        rig.close()
    r = s.results[0]
    assert spoofers and spoofers[0].sent > 100, r.status
    assert r.status == "stopped: force limit", r.status
    c = s.sensor.counters
    assert c["foreign"] == 0 and c["duplicates"] == 0  # the kernel dropped every spoofed one
    seq = int(r.trip.detail.split("ft_sequence ")[1].split()[0])
    with open_experiment(r.path) as e:
        tip = np.linalg.norm(e["force/tip"], axis=1)
        i = np.flatnonzero(e["force/ft_sequence"] == seq)[0]
        assert tip[i] > 0.25
    truth = open_truth(rig.truth_path)
    cmds, t_cmd = truth["hexapod/command"], truth["hexapod/t_recv_ns"]
    k = np.flatnonzero(truth["netft/ft_sequence"] == seq)[0]
    assert np.any((cmds == "#24") & (t_cmd >= truth["netft/t_send_ns"][k]))


# --- calibration ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [("cfgcpf", "nan"), ("cfgcpf", "inf"), ("cfgcpt", "NaN"), ("cfgcpt", "-inf"),
     ("cfgcpf", "1e12"), ("cfgcpf", "0.5")],
)  # fmt: skip
def test_a_broken_http_calibration_is_refused_naming_url_field_and_value(rig, field, value):
    make, sensor = rig
    mock, ready = make(served_calibration={field: value})
    with pytest.raises(FTSensorError) as e:
        sensor(mock, ready, calibration_source="http")
    text = str(e.value)
    assert f"http://{ready['http']}/netftapi2.xml" in text
    assert f"{field} = {float(value)!r}" in text or f"{field} = {value}" in text
    assert "must" in text  # the rule
    assert mock.stats["http_requests"] == 1


@pytest.mark.parametrize(
    "served",
    [{"counts_per_force": 0}, {"counts_per_torque": 0}, {"counts_per_force": 4_000_000_000},
     {"scale_factors": (0, 1, 1, 1, 1, 1)}],
)  # fmt: skip
def test_a_broken_readcalinfo_is_refused_naming_the_box_field_and_value(rig, served):
    make, sensor = rig
    mock, ready = make(served_calibration=served)
    with pytest.raises(FTSensorError) as e:
        sensor(mock, ready, calibration_source="tcp")
    text = str(e.value)
    field, value = next(iter(served.items()))
    assert ready["tcp"] in text and field in text and str(value) in text and "must" in text


@pytest.mark.parametrize(
    "kw",
    [{"counts_per_force": math.nan}, {"counts_per_torque": math.inf},
     {"counts_per_force": -1e6}, {"scale_factors": (1, 1, 1, 1, 1, 2.5)}],
)  # fmt: skip
def test_a_broken_config_calibration_is_refused(kw):
    with pytest.raises(FTSensorError, match="must"):
        ForceSensor(calibration_source="config", **kw)
    good = {"counts_per_force": 1e6, "counts_per_torque": 1e6}
    with pytest.raises(FTSensorError, match="must"):  # a Calibration built by hand, too
        ForceSensor(calibration=Calibration(**{**good, **kw}))


def test_a_nan_calibration_from_the_box_stops_the_session_before_any_motion(mock_rig, tmp_path):
    mock_rig.netft.served_calibration = {"cfgcpf": "nan"}
    with pytest.raises(FTSensorError, match="cfgcpf = nan"):
        run_session(
            mock_rig, tmp_path / "nan", duration_s=2.0,
            overrides=merged(FAST, {"ftsensor": {"calibration": "http"}}),
        )  # fmt: skip
    time.sleep(0.2)
    moves = [text for _, text in mock_rig.hexapod.command_log if text.startswith("MOV")]
    assert moves == []


@settings(max_examples=60, deadline=None)
@given(
    cpf=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(1e-3, 1e12)),
    cpt=st.one_of(st.just(1e6), st.floats(allow_nan=True, allow_infinity=True)),
    unit=st.sampled_from(sorted(codec.FORCE_TO_SI)),
)
def test_an_accepted_calibration_maps_a_32_bit_rail_count_to_a_finite_full_scale(cpf, cpt, unit):
    """Counts that saturate the 32-bit count never turn into inf, NaN or a small force: either the
    calibration is refused, or the rail is finite and at least the Nano43's full scale (36 N,
    0.5 N·m), so it is over any force limit the config allows."""
    cal = Calibration(cpf, cpt, force_unit=unit)
    try:
        s = ForceSensor(calibration=cal)
    except FTSensorError as e:
        assert "must" in str(e)
        return
    s.close()
    rail = [(2**31 - 1) * k for k in cal.to_si]
    assert all(math.isfinite(v) for v in rail)
    assert min(rail[:3]) >= 36.0 and min(rail[3:]) >= 0.5

"""The RDT driver against the mock Net F/T, through real UDP/TCP/HTTP sockets on 127.0.0.1."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from drivers.ftsensor import ForceSensor, FTSensorError, codec
from mocks.clock import DeviceClock
from tests._ftsensor_helpers import (
    Constant,
    TruthRows,
    netft_rig,  # noqa: F401  (the `rig` fixture)
)

pytestmark = pytest.mark.timeout(60)


def stream(sensor: ForceSensor, seconds: float, settle: float = 0.1, close: bool = False) -> list:
    """Stream for `seconds`; with `close`, the receive thread is joined before the queue is read,
    so the counters and the records returned describe the same datagrams (a record that lands
    between drain() and a counter read would otherwise be counted but not returned)."""
    sensor.start()
    time.sleep(seconds)
    sensor.stop()
    time.sleep(settle)  # what is in flight arrives
    if close:
        sensor.close()
    return sensor.drain()


def test_two_seconds_at_500hz_give_1000_records_and_none_lost(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=500.0)
    s = sensor(mock, ready)
    out = stream(s, 2.4, close=True)
    # host time of each record on the final fitted line: a 2 s window holds 500 Hz * 2 s
    t = [s.clock.predict(x.ft_sequence) for x in out]
    in_window = [x for x, tx in zip(out, t, strict=True) if tx - t[0] < 2_000_000_000]
    assert abs(len(in_window) - 1000) <= 2
    c = s.counters
    assert (c["lost"], c["duplicates"], c["out_of_order"], c["overflow"]) == (0, 0, 0, 0)
    assert c["received"] == mock.stats["sent_records"] == len(out)
    assert [x.rdt_sequence for x in out] == list(range(1, len(out) + 1))
    assert np.all(np.diff([x.ft_sequence for x in out]) == 1)
    assert out[0].wrench[0] == pytest.approx(out[0].counts[0] / 1e6)


def test_lost_count_equals_what_the_mock_dropped_at_5_percent_loss(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0, loss=0.05, seed=3)
    s = sensor(mock, ready)
    out = stream(s, 2.0, close=True)
    last = out[-1].rdt_sequence
    dropped_before_last = sum(1 for q in mock.dropped_sequences if q < last)
    assert mock.stats["dropped_records"] > 50
    assert s.counters["lost"] == dropped_before_last
    assert s.counters["received"] + s.counters["lost"] == last
    got = {x.rdt_sequence for x in out}
    assert got.isdisjoint(mock.dropped_sequences)


def test_reordered_and_duplicated_datagrams_are_dropped_and_counted(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0, reorder=0.05, duplicate=0.05, seed=5)
    s = sensor(mock, ready)
    out = stream(s, 2.0, close=True)
    seqs = [x.rdt_sequence for x in out]
    c = s.counters
    assert np.all(np.diff(seqs) >= 1)  # handed on once each, in order
    assert len(seqs) + c["out_of_order"] == mock.stats["sent_records"]  # late ones dropped
    assert mock.stats["reordered"] > 20 and mock.stats["duplicated"] > 20
    assert c["lost"] == 0
    assert c["out_of_order"] == mock.stats["reordered"]
    assert c["duplicates"] == mock.stats["duplicated"]


def test_corrupted_datagrams_are_counted_as_malformed_and_ignored(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0, corrupt=0.05, seed=7)
    s = sensor(mock, ready)
    out = stream(s, 1.5, close=True)
    assert mock.stats["corrupted"] > 20
    assert s.counters["malformed"] == mock.stats["corrupted"]
    last = out[-1].rdt_sequence
    assert s.counters["lost"] == sum(1 for q in mock.dropped_sequences if q < last)


def test_mock_ignores_and_counts_malformed_requests(rig):
    make, sensor = rig
    mock, ready = make()
    host, port = ready["udp"].split(":")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
        u.settimeout(0.3)
        for bad in (
            b"\x12\x34\x00\x02",
            bytes.fromhex("4321000200000000"),
            bytes.fromhex("1234007700000000"),
        ):
            u.sendto(bad, (host, int(port)))
        with pytest.raises(TimeoutError):
            u.recvfrom(100)
    assert mock.stats["malformed_requests"] == 3
    assert mock.stats["starts"] == 0


def test_buffered_mode_delivers_every_record_of_multi_record_datagrams(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=2000.0, buffer_size=8)
    s = sensor(mock, ready, mode="buffered")
    out = stream(s, 1.0, close=True)
    assert mock.stats["sent_datagrams"] * 8 >= mock.stats["sent_records"] > 1500
    assert [x.rdt_sequence for x in out] == list(range(1, len(out) + 1))
    assert s.counters["lost"] == 0 and len(out) == mock.stats["sent_records"]
    assert all(x.t_ns <= x.t_recv_ns for x in out)  # 8 records, one receive time: none after it


def test_sample_count_stops_after_that_many_records(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0)
    s = sensor(mock, ready, sample_count=100)
    out = stream(s, 0.4)
    assert [x.rdt_sequence for x in out] == list(range(1, 101))


def test_rdt_sequence_restarts_at_one_while_ft_sequence_runs_on(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0)
    s = sensor(mock, ready)
    first = stream(s, 0.3)
    time.sleep(0.2)
    second = stream(s, 0.3)
    assert first[0].rdt_sequence == 1 and second[0].rdt_sequence == 1
    assert second[0].ft_sequence - first[-1].ft_sequence > 150  # the box sampled meanwhile
    assert s.counters["duplicates"] == 0 and s.counters["lost"] == 0


def test_latest_client_takes_the_stream(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0)
    a = sensor(mock, ready)
    b = sensor(mock, ready)
    a.start()
    time.sleep(0.2)
    b.start()
    time.sleep(0.1)
    a.drain()
    time.sleep(0.2)
    assert len(a.drain()) <= 2  # at most what was in flight
    assert len(b.drain()) > 150
    b.stop()


def test_bias_zeroes_the_output(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0, wrench_provider=Constant((1.0, -2.0, 3.0, 0.1, 0.0, -0.2)))
    s = sensor(mock, ready)
    s.start()
    time.sleep(0.2)
    before = np.array([x.wrench for x in s.drain()])
    assert before[:, 0].mean() == pytest.approx(1.0 + mock.device_bias[0], abs=0.01)
    s.bias()
    time.sleep(0.05)
    s.drain()
    time.sleep(0.3)
    after = np.array([x.wrench for x in s.drain()])
    s.stop()
    assert len(after) > 200
    assert np.all(np.abs(after[:, :3].mean(axis=0)) < 0.003)  # noise 3 mN, mean of 300
    assert np.all(np.abs(after[:, 3:].mean(axis=0)) < 1e-4)
    assert mock.stats["biases"] == 1


@pytest.mark.parametrize("source", ["http", "tcp"])
def test_calibration_is_read_from_the_box(rig, source):
    make, sensor = rig
    mock, ready = make(counts_per_force=2_000_000, counts_per_torque=500_000)
    s = sensor(mock, ready, calibration_source=source)
    cal = s.calibration
    assert (cal.counts_per_force, cal.counts_per_torque) == (2e6, 5e5)
    assert (cal.force_unit, cal.torque_unit, cal.source) == ("N", "N-m", source)
    x = stream(s, 0.1)[0]
    assert x.wrench[2] == pytest.approx(x.counts[2] / 2e6)
    assert x.wrench[4] == pytest.approx(x.counts[4] / 5e5)
    assert mock.stats[f"{source}_requests"] >= 1


def test_mock_serves_the_calibration_xml_with_calcpf_and_calcpt(rig):
    import urllib.request
    import xml.etree.ElementTree as ET

    make, _ = rig
    mock, ready = make(counts_per_force=2_000_000, counts_per_torque=500_000)
    with urllib.request.urlopen(f"http://{ready['http']}/netftcalapi.xml", timeout=2) as r:
        root = ET.fromstring(r.read())
    assert root.tag == "netftCalibration"
    assert (root.findtext("calcpf"), root.findtext("calcpt")) == ("2000000", "500000")
    assert root.findtext("calpn") == "SI-36-0.5"


def test_calibration_failure_names_the_address():
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        port = srv.getsockname()[1]
    with pytest.raises(FTSensorError, match=f"127.0.0.1:{port}"):
        ForceSensor(host="127.0.0.1", tcp_port=port, calibration_source="tcp")


def test_saturation_and_latched_threshold_are_surfaced(rig):
    make, sensor = rig
    provider = Constant((0.0, 0.0, -50.0, 0.0, 0.0, 0.0))  # beyond the 36 N range
    mock, ready = make(rate_hz=1000.0, wrench_provider=provider, threshold_n=10.0)
    s = sensor(mock, ready)
    s.start()
    time.sleep(0.15)
    x = s.drain()[-1]
    st = codec.decode_status(x.status)
    assert st.saturated and st.latched and s.status.saturated
    assert x.wrench[2] == pytest.approx(-36.0, abs=0.05)  # clipped at the range
    provider.value = np.zeros(6)
    time.sleep(0.1)
    s.drain()
    time.sleep(0.05)
    assert all(codec.decode_status(y.status).latched for y in s.drain())
    assert not s.status.saturated and s.status.latched and not s.status.error
    s.clear_latch()
    time.sleep(0.1)
    s.drain()
    time.sleep(0.05)
    assert all(y.status == 0 for y in s.drain())
    s.stop()
    assert s.counters["saturated"] > 0 and s.counters["latched"] > 0


def test_a_stall_is_detected_reported_and_ends(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=500.0)
    s = sensor(mock, ready, stale_periods=25)  # 50 ms
    events = []
    s.add_stall_listener(events.append)
    s.start()
    time.sleep(0.3)
    mock.set_faults(stall_ms=400)
    time.sleep(0.7)
    s.stop()
    time.sleep(0.05)
    out = s.drain()
    assert [e["kind"] for e in events] == ["stall", "resumed"]
    assert s.counters["stalls"] == 1 and s.counters["lost"] == 0
    assert 0.3e9 < events[1]["duration_ns"] < 0.6e9
    jump = max(np.diff([x.ft_sequence for x in out]))
    assert 150 <= jump <= 230  # the box kept sampling at 500 Hz; ~200 ticks were not sent
    assert mock.stats["stalled_ticks"] == jump - 1
    assert s.stalls[0]["last_ft_sequence"] in {x.ft_sequence for x in out}


def test_start_is_retried_then_fails_naming_the_address(rig):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        silent.settimeout(0.01)
        port = silent.getsockname()[1]
        s = ForceSensor(
            host="127.0.0.1",
            udp_port=port,
            calibration_source="config",
            start_retries=4,
            start_retry_timeout_s=0.05,
        )
        try:
            with pytest.raises(FTSensorError, match=rf"127\.0\.0\.1:{port} after 4 start"):
                s.start()
            seen = []
            while True:
                try:
                    seen.append(silent.recvfrom(64)[0])
                except TimeoutError:
                    break
        finally:
            s.close()
    assert seen[:4] == [codec.pack_request(codec.CMD_REALTIME, 0)] * 4


def test_listeners_run_in_the_receive_thread_and_overflow_is_counted(rig):
    make, sensor = rig
    mock, ready = make(rate_hz=1000.0)
    s = sensor(mock, ready, queue_size=16)
    threads, seen = set(), []

    def listener(x):
        threads.add(threading.current_thread().name)
        seen.append(x.rdt_sequence)

    s.add_listener(listener)
    stream(s, 0.3, close=True)
    c = s.counters
    assert threads == {"netft-rdt-rx"}
    assert seen == list(range(1, len(seen) + 1))
    # every accepted record reached the listener; the only records not accepted are those a
    # retried start re-sent (a loaded host's first record can miss the retry's deadline, and
    # the box restarts rdt_sequence at 1 for every request): duplicates, only then
    assert len(seen) == c["received"] - c["duplicates"], c
    assert c["duplicates"] == 0 or mock.stats["starts"] > 1, (c, mock.stats)
    assert c["delivered"] == 16 and c["overflow"] == len(seen) - 16 > 100


def test_dejittered_times_track_the_send_times_under_1ms_jitter_and_1000ppm_drift(rig):
    make, sensor = rig
    truth = TruthRows()
    clock = DeviceClock(offset_ns=1_500_000_000, drift_ppm=1000.0, jitter_ns=1_000_000, seed=2)
    mock, ready = make(rate_hz=500.0, clock=clock, truth=truth)
    s = sensor(mock, ready)
    out = stream(s, 4.0)
    sent = truth.send_times_by_ft()
    tail = out[1000:]  # once the fit's window is full
    err = np.array([x.t_ns - sent[x.ft_sequence] for x in tail], float)
    raw = np.array([x.t_recv_ns - sent[x.ft_sequence] for x in tail], float)
    rms = float(np.sqrt(np.mean(err**2)))
    raw_rms = float(np.sqrt(np.mean((raw - raw.mean()) ** 2)))
    assert len(tail) > 800
    st = s.clock_stats()
    pct = (1, 50, 99)
    why = (
        f"error p1/p50/p99 {np.percentile(err, pct) / 1e6} ms, receive delay p1/p50/p99 "
        f"{np.percentile(raw, pct) / 1e6} ms, fit {st}"
    )
    assert rms < 0.25 * 2_000_000, why  # well under one 2 ms period
    assert rms < raw_rms
    # the device runs 1000 ppm fast; the fit's slope over a 2 s window is good to ~50 ppm
    assert st["rate_ns_per_count"] == pytest.approx(2e6 / (1 + 1000e-6), rel=2e-4)


def test_dejittered_times_stay_on_the_send_times_through_400ms_receive_stalls(rig):
    """The link holds the datagrams for 400 ms, twice, and delivers each hold in one burst (as
    a receive thread that stalls sees them). The fit leaves the stalled bins out: the times stay
    within a period of the send times (the earlier fit was pulled tens of ms off)."""
    make, sensor = rig
    truth = TruthRows()
    clock = DeviceClock(offset_ns=1_500_000_000, drift_ppm=100.0, jitter_ns=1_000_000, seed=3)
    mock, ready = make(rate_hz=500.0, clock=clock, truth=truth)
    s = sensor(mock, ready)
    holds = [threading.Timer(at, mock.set_faults, kwargs={"hold_ms": 400}) for at in (2.5, 3.7)]
    for h in holds:
        h.start()
    out = stream(s, 5.0, settle=0.6)
    sent = truth.send_times_by_ft()
    tail = out[1000:]
    err = np.array([x.t_ns - sent[x.ft_sequence] for x in tail], float)
    delay = np.array([x.t_recv_ns - sent[x.ft_sequence] for x in tail], float)
    why = (f"error p1/p50/p99/max {np.percentile(err, (1, 50, 99, 100)) / 1e6} ms, receive "
           f"delay max {delay.max() / 1e6:.1f} ms, fit {s.clock_stats()}")  # fmt: skip
    assert len(tail) > 1200 and delay.max() > 300e6, why  # the holds happened
    assert np.sqrt(np.mean(err**2)) < 0.5e6 and np.max(np.abs(err)) < 2e6, why


def test_from_config_builds_a_working_sensor_from_the_default_section(rig):
    from rig.config import load

    make, _ = rig
    mock, ready = make(rate_hz=500.0)
    cfg = load()
    section = dict(cfg["ftsensor"])
    host, tcp = ready["tcp"].rsplit(":", 1)
    section.update(host=host, udp_port=int(ready["udp"].rsplit(":", 1)[1]), tcp_port=int(tcp))
    stale = cfg["safety"]["wrench_stale_periods"]
    with ForceSensor.from_config(section, stale_periods=stale) as s:
        assert s.calibration.source == "tcp"
        # the one stale setting of the wrench stream: the driver's stall period is the watchdog's
        assert s.source.stale_ns == int(stale * 1e9 / section["rate_hz"])
        out = stream(s, 0.2)
        assert len(out) > 50 and s.counters["lost"] == 0

"""The CAN client against the mock's CAN responder on python-can's virtual bus."""

from __future__ import annotations

import threading
import time
import uuid

import can
import numpy as np
import pytest

from drivers.ftsensor import ForceSensor, FTSensorError, codec
from mocks.netft import NetFTMock
from tests._ftsensor_helpers import Constant, endpoint

pytestmark = pytest.mark.timeout(60)

WRENCH = (0.5, -1.25, 3.0, 0.02, -0.01, 0.005)


@pytest.fixture
def can_rig():
    """(mock, make_sensor(**kw)) on a fresh virtual channel; everything closed afterwards."""
    channel = f"netft-{uuid.uuid4().hex[:8]}"
    mock = NetFTMock(
        rate_hz=1000.0,
        wrench_provider=Constant(WRENCH),
        can_interface="virtual",
        can_channel=channel,
        can_base_id=0x10,
    )
    ready = mock.start()
    assert ready["can"] == f"virtual:{channel}"
    sensors = []

    def make(**kw):
        host, tcp = endpoint(ready["tcp"])
        s = ForceSensor(
            "can",
            host=host,
            tcp_port=tcp,
            calibration_source="tcp",
            can_interface="virtual",
            can_channel=channel,
            can_base_id=0x10,
            rate_hz=200.0,
            **kw,
        )
        sensors.append(s)
        return s

    yield mock, make
    for s in sensors:
        s.close()
    mock.close()


def run(sensor, seconds):
    sensor.start()
    time.sleep(seconds)
    sensor.stop()
    time.sleep(0.05)
    return sensor.drain()


@pytest.mark.parametrize("data", ["long", "short"])
def test_can_data_gives_wrench_samples_near_the_true_wrench(can_rig, data):
    mock, make = can_rig
    s = make(can_data=data)
    out = run(s, 0.5)
    assert len(out) > 50
    w = np.array([x.wrench for x in out])
    expected = np.array(WRENCH) + mock.device_bias
    tol = [0.01] * 3 + [1e-3] * 3 if data == "long" else [0.01] * 3 + [2e-3] * 3
    assert np.all(np.abs(w.mean(axis=0) - expected) < tol)
    assert [x.rdt_sequence for x in out] == list(range(1, len(out) + 1))
    ft = np.array([x.ft_sequence for x in out])
    assert np.all(np.diff(ft) >= 0)  # the box's sample number (16-bit in short data, unwrapped)
    assert np.median(np.diff(ft)) == 5  # a 1000 Hz box polled at 200 Hz
    assert s.counters["malformed"] == 0
    assert s.counters["lost"] <= len(out) // 50  # an answer later than 20 ms (a loaded host)
    assert mock.stats["can_requests"] >= len(out)


def test_short_data_counts_are_scaled_by_the_calibration_scale_factors(can_rig):
    mock, make = can_rig
    s = make(can_data="short")
    x = run(s, 0.1)[0]
    for c, f in zip(x.counts, mock.scale_factors, strict=True):
        assert c % f == 0


def test_can_bias_zeroes_the_output(can_rig):
    mock, make = can_rig
    s = make(can_data="long")
    s.start()
    time.sleep(0.1)
    s.bias()
    time.sleep(0.1)
    s.drain()
    time.sleep(0.5)
    w = np.array([x.wrench for x in s.drain()])
    s.stop()
    assert mock.stats["biases"] == 1
    assert len(w) > 50
    assert np.all(np.abs(w[:, :3].mean(axis=0)) < 0.003)


def test_can_clear_latch_reaches_the_box(can_rig):
    mock, make = can_rig
    s = make(can_data="long")
    mock._latched = True
    s.start()
    time.sleep(0.1)
    assert s.status.latched
    s.clear_latch()
    time.sleep(0.1)
    s.drain()
    time.sleep(0.05)
    out = s.drain()
    s.stop()
    assert mock.stats["latch_clears"] == 1 and all(x.status == 0 for x in out)


def test_no_can_answer_is_a_clear_error():
    channel = f"empty-{uuid.uuid4().hex[:8]}"
    s = ForceSensor(
        "can", calibration_source="config", can_interface="virtual", can_channel=channel
    )
    try:
        with pytest.raises(FTSensorError, match=f"virtual:{channel} base 0x1"):
            s._client.start(timeout_s=0.2)
    finally:
        s.close()


# --- a hostile bus: frames and sample numbers that are not the box's live readings ----------


class Rogue:
    """Another node on the bus answering each long-data request to `base` with answer(i)."""

    def __init__(self, channel: str, base: int, answer):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.base = base
        self.answer = answer
        self.answers = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rogue-can", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None or msg.arbitration_id != self.base or msg.data[:1] != b"\x01":
                continue
            for off, data in self.answer(self.answers):
                self.bus.send(can.Message(arbitration_id=self.base + off, data=data,
                                          is_extended_id=False))  # fmt: skip
            self.answers += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


def _can_sensor(channel: str, **kw) -> ForceSensor:
    return ForceSensor(
        "can", calibration_source="config", can_interface="virtual", can_channel=channel,
        can_base_id=0x10, rate_hz=200.0, **kw,
    )  # fmt: skip


def test_a_replayed_can_answer_is_a_stall_not_a_live_stream():
    """The same answer again and again (a frozen box, or a replay) must not feed the force check
    as if it were live: repeats are counted and not handed on, and the stall opens."""
    channel = f"replay-{uuid.uuid4().hex[:8]}"
    frozen = codec.pack_can_long((0, 0, 1000, 0, 0, 0), 0, 4242)
    rogue = Rogue(channel, 0x10, lambda i: frozen)
    s = _can_sensor(channel, stale_periods=10)  # 50 ms
    events: list[dict] = []
    s.add_stall_listener(events.append)
    try:
        out = run(s, 0.5)
    finally:
        s.close()
        rogue.close()
    assert rogue.answers > 50
    assert len(out) == 1 and out[0].ft_sequence == 4242  # the first answer, once
    assert s.counters["repeated_samples"] >= rogue.answers - 2
    assert [e["kind"] for e in events][:1] == ["stall"]


def test_a_can_sample_number_that_steps_back_is_a_fault_and_repeated_faults_stop():
    channel = f"back-{uuid.uuid4().hex[:8]}"

    def answer(i: int):
        sample = 500 + i if 20 <= i < 25 else 1000 + 5 * i  # five answers from the past
        return codec.pack_can_long((0, 0, i, 0, 0, 0), 0, sample)

    rogue = Rogue(channel, 0x10, answer)
    s = _can_sensor(channel)
    faults: list[dict] = []
    s.add_fault_listener(faults.append)
    try:
        out = run(s, 0.4)
    finally:
        s.close()
        rogue.close()
    ft = [x.ft_sequence for x in out]
    assert len(ft) > 40 and np.all(np.diff(ft) > 0)  # never a step back handed on
    assert not {500 + i for i in range(20, 25)} & set(ft)
    assert s.counters["sequence_faults"] == 5
    assert [f["stop"] for f in faults] == [False, False, True, True, True]
    assert "behind" in faults[0]["detail"]


def test_error_and_remote_frames_with_answer_ids_are_not_taken_as_data():
    channel = f"frames-{uuid.uuid4().hex[:8]}"
    s = _can_sensor(channel)  # not started: its thread does not read the bus
    node = can.Bus(interface="virtual", channel=channel)
    try:
        frames = codec.pack_can_long((1, 2, 3, 4, 5, 6), 0, 77)
        msgs = [can.Message(arbitration_id=0x10 + off, data=d, is_extended_id=False)
                for off, d in frames]  # fmt: skip
        msgs.insert(2, can.Message(arbitration_id=0x13, is_remote_frame=True, dlc=8))
        msgs.insert(
            4,
            can.Message(
                arbitration_id=0x14, is_error_frame=True, data=bytes(8), is_extended_id=False
            ),
        )
        for m in msgs:
            node.send(m)
        got = s._client._collect(codec.CAN_LONG_OFFSETS, time.monotonic() + 1.0)
    finally:
        node.shutdown()
        s.close()
    assert got == dict(frames)
    assert s.counters["foreign_frames"] == 2

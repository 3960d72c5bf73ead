"""The CAN client against the mock's CAN responder on python-can's virtual bus."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from drivers.ftsensor import ForceSensor, FTSensorError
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

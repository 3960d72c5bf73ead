"""Shared pieces of the force-sensor tests: a truth collector and mock/driver wiring."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from drivers.ftsensor import ForceSensor
from mocks.netft import NetFTMock


class TruthRows:
    """Collects what the mock reports it sent (the TruthWriter's netft_sent face)."""

    def __init__(self):
        self.rows: list[tuple] = []
        self._lock = threading.Lock()

    def netft_sent(self, t_send_ns, rdt_sequence, ft_sequence, counts, wrench_true, t_emit_ns=None):
        with self._lock:
            self.rows.append((t_send_ns, rdt_sequence, ft_sequence, tuple(counts)))

    def send_times_by_ft(self) -> dict[int, int]:
        with self._lock:
            return {r[2]: r[0] for r in self.rows}


def endpoint(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


def sensor_for(mock: NetFTMock, ready: dict, **kw) -> ForceSensor:
    host, udp = endpoint(ready["udp"])
    _, tcp = endpoint(ready["tcp"])
    _, http = endpoint(ready["http"])
    kw.setdefault("rate_hz", mock.rate_hz)
    return ForceSensor(host=host, udp_port=udp, tcp_port=tcp, http_port=http, **kw)


class Constant:
    """A wrench provider whose value a test can change while the mock runs."""

    def __init__(self, wrench=(0.0,) * 6):
        self.value = np.asarray(wrench, float)

    def __call__(self, t_ns: int) -> np.ndarray:
        return self.value


@pytest.fixture(name="rig")
def netft_rig():
    """make(**mock_kw) -> (mock, ready); sensor(mock, ready, **kw) -> ForceSensor; all closed."""
    opened = []

    def make(**kw):
        mock = NetFTMock(**kw)
        opened.append(mock)
        return mock, mock.start()

    def sensor(mock, ready, **kw):
        s = sensor_for(mock, ready, **kw)
        opened.append(s)
        return s

    yield make, sensor
    for obj in reversed(opened):
        obj.close()

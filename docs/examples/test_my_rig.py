"""A test a lab can copy into its own suite: its analysis run against the mock rig.

`mock_rig` comes from the installed package (its pytest11 entry point registers `rig.testing`),
so nothing is imported for it. Do not add `pytest_plugins = ["rig.testing"]` where the package is
installed: pytest then refuses the module ("Plugin already registered under a different name").
This file lives outside tests/, so the project's own runs never collect it:

    .venv/bin/python -m pytest -q docs/examples/test_my_rig.py

The OCT runs at a quarter of its depth (the `mock_rig` marker's override): a test that does not
look at the volumes' size should not pay for rendering full ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ftsensor import ForceSensor
from drivers.oct import StreamGrabber

LIGHT_OCT = {"oct": {"shape": [32, 32, 108]}}


def sensor_for(cfg) -> ForceSensor:
    ft = cfg["ftsensor"]
    return ForceSensor(
        host=ft["host"], udp_port=ft["udp_port"], tcp_port=ft["tcp_port"],
        http_port=ft["http_port"], rate_hz=ft["rate_hz"],
    )  # fmt: skip


def next_of(source, timeout_s: float = 5.0):
    item = source.get(timeout=timeout_s)
    assert item is not None, f"nothing from {type(source).__name__} in {timeout_s} s"
    return item


@pytest.mark.mock_rig(overrides=LIGHT_OCT)
def test_the_force_sensor_streams_and_reads_gravity_out_of_contact(mock_rig):
    cfg = mock_rig.config()  # a rig.config.Config pointing at the mock's loopback endpoints
    with sensor_for(cfg) as sensor:
        sensor.start()
        records = [next_of(sensor.source) for _ in range(250)]  # half a second at 500 Hz
    forces = np.array([r.wrench[:3] for r in records])
    assert np.all(np.isfinite(forces))
    # out of contact the sensor reads the tool's weight (about 0.13 N) plus bias, never a push
    assert np.linalg.norm(forces.mean(axis=0)) < 2.0


@pytest.mark.mock_rig(overrides=LIGHT_OCT)
def test_a_volume_arrives_with_the_configured_shape(mock_rig):
    oc = mock_rig.config()["oct"]
    with StreamGrabber(oc["url"], shape=tuple(oc["shape"]), rate_hz=oc["rate_hz"]) as grabber:
        grabber.start()
        volume = next_of(grabber)
    assert volume.data.shape == (32, 32, 108)


@pytest.mark.mock_rig(overrides=LIGHT_OCT)
def test_my_tool_sees_a_net_ft_stall(mock_rig):
    """Fault injection: the mock's devices are in this process (mock_rig.netft, .hexapod, .oct)."""
    cfg = mock_rig.config()
    with sensor_for(cfg) as sensor:
        sensor.start()
        next_of(sensor.source)
        mock_rig.netft.set_faults(stall_ms=400)
        gaps = []
        last = next_of(sensor.source).t_ns
        for _ in range(400):
            r = next_of(sensor.source)
            gaps.append(r.t_ns - last)
            last = r.t_ns
    assert max(gaps) > 300e6  # the 400 ms stall is visible in the records' times

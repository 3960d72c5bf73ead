"""The mock hides its truth: `[mock]` holds the real tool, surface and OCT latency, off the
stack's beliefs by realistic errors, and the truth file records them as attributes."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mocks.oct import OCTMock, Surface
from mocks.truth import TruthWriter, open_truth
from recorder.transform import pi_rotation
from rig.config import ConfigError, load
from rig.settings_mock import TRUTH_KEYS
from rig.testing import start_mock_rig
from tests._oct_helpers import draining_client


def test_the_default_truth_differs_from_the_stacks_beliefs_by_realistic_errors():
    cfg = load()
    m, t, s = cfg["mock"], cfg["tool"], cfg["session"]
    assert m["tool_mass_kg"] / t["mass_kg"] == pytest.approx(1.15)
    assert np.linalg.norm(np.subtract(m["tool_com_mm"], t["com_mm"])) == pytest.approx(3.0)
    r = pi_rotation(m["sensor_rotation_deg"]).T @ pi_rotation(t["sensor_rotation_deg"])
    angle = np.degrees(np.arccos((np.trace(r) - 1) / 2))
    assert 1.4 < angle < 1.6
    assert m["surface_z_mm"] - s["surface_z_mm"] == pytest.approx(-0.3)
    n = pi_rotation([*m["surface_tilt_deg"], 0.0])[:, 2]
    assert np.degrees(np.arccos(n[2])) == pytest.approx(1.0, abs=0.01)
    assert m["oct_latency_ns"] == 4_000_000 and cfg["oct"]["latency_offset_ns"] == 0
    assert set(TRUTH_KEYS) <= set(m.keys())


def test_a_negative_oct_latency_is_refused():
    with pytest.raises(ConfigError, match="mock.oct_latency_ns"):
        load(overrides={"mock": {"oct_latency_ns": -1}})
    with pytest.raises(ValueError, match="latency_ns = -5"):
        OCTMock(latency_ns=-5)


def test_the_truth_file_records_the_hidden_truth_as_attributes(tmp_path):
    rig = start_mock_rig(tmp_path, overrides={"mock": {"tool_mass_kg": 0.02}})
    rig.close()
    attrs = open_truth(tmp_path / "truth.h5").attrs
    m = load()["mock"]
    assert attrs["tool_mass_kg"] == 0.02
    assert attrs["tool_com_mm"] == m["tool_com_mm"]
    assert attrs["sensor_rotation_deg"] == m["sensor_rotation_deg"]
    assert attrs["surface_z_mm"] == m["surface_z_mm"]
    assert attrs["surface_tilt_deg"] == m["surface_tilt_deg"]
    assert attrs["oct_latency_ns"] == m["oct_latency_ns"]


def test_each_volume_shows_the_world_one_latency_before_its_stamp(tmp_path):
    asked: list[int] = []

    def provider(t_ns: int) -> Surface:
        asked.append(int(t_ns))
        return Surface()

    truth = TruthWriter(tmp_path / "t.h5")
    oct_ = OCTMock(rate_hz=60.0, shape=(8, 8, 64), surface_provider=provider, truth=truth,
                   latency_ns=4_000_000)  # fmt: skip
    oct_.start()
    with draining_client(oct_.port):
        time.sleep(0.6)
    oct_.close()
    truth.close()
    t = open_truth(tmp_path / "t.h5")
    assert len(t["oct/frame_index"]) >= 10
    shown = np.array(asked)[t["oct/frame_index"]]
    assert np.array_equal(t["oct/t_mid_ns"] - shown, np.full(len(shown), 4_000_000))

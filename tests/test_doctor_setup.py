"""`rig doctor`'s checks of what the lab set up: the Net F/T calibration against the Nano43's full
scale, the calibration fragments (age, merged or not) and an estimator checkpoint that must make
an estimate from volumes of the configured [oct] shape."""

from __future__ import annotations

import os
import time

import pytest

from drivers.ftsensor.calibration import Calibration
from rig.config import load
from rig.doctor.rows import FAIL, OK, WARN, Rows
from rig.doctor.setup import estimator_rows, fragment_rows, full_scale_rows


def _rows_by_check(rows: Rows) -> dict:
    return {r.check: r for r in rows}


def test_the_nano43_calibration_of_the_mock_fits_its_full_scale_and_resolves_a_millinewton():
    rows = Rows()
    full_scale_rows(Calibration(1_000_000, 1_000_000, "N", "N-m"), rows)
    got = _rows_by_check(rows)
    assert got["full scale in counts"].verdict == OK
    assert got["full scale in counts"].measured.startswith("36 N = 3.6e+07 counts")
    assert got["force per count"].measured == "0.001 mN" and got["force per count"].verdict == OK


def test_a_coarse_calibration_warns_that_the_labels_will_be_quantised():
    rows = Rows()
    full_scale_rows(Calibration(1000, 1_000_000, "N", "N-m"), rows)  # 1 mN per count... x1000
    got = _rows_by_check(rows)
    assert got["full scale in counts"].verdict == OK  # 36 000 counts still fit
    assert got["force per count"].measured == "1 mN" and got["force per count"].verdict == OK
    rows = Rows()
    full_scale_rows(Calibration(500, 1_000_000, "N", "N-m"), rows)  # 2 mN per count
    got = _rows_by_check(rows)
    assert got["full scale in counts"].verdict == FAIL  # 18 000 counts: under 2**15
    assert got["force per count"].verdict == WARN and "quantised" in got["force per count"].fix


def _fragment(folder, name: str, text: str, days_old: float = 0.0):
    p = folder / name
    p.write_text(text)
    t = time.time() - days_old * 86400
    os.utime(p, (t, t))
    return p


def test_fragments_are_reported_with_their_age_and_whether_the_config_holds_them(tmp_path):
    cfg = load(overrides={"tool": {"mass_kg": 0.0123}})
    _fragment(tmp_path, "calibrate-tool.toml", "# fit\n[tool]\nmass_kg = 0.0123\n", days_old=2)
    _fragment(tmp_path, "calibrate-surface.toml", "[session]\nsurface_z_mm = -11.5\n")
    _fragment(tmp_path, "calibrate-latency.toml", "[oct]\nlatency_offset_ns = 0\n", days_old=45)
    _fragment(tmp_path, "calibrate-broken.toml", "[tool\n")
    rows = Rows()
    fragment_rows(cfg, rows, tmp_path)
    got = _rows_by_check(rows)
    tool = got["fragment calibrate-tool.toml"]
    assert tool.verdict == OK and tool.measured.startswith("2.0 days old; merged")
    surface = got["fragment calibrate-surface.toml"]
    assert (
        surface.verdict == WARN
        and "not in the config: ['session.surface_z_mm']" in surface.measured
    )
    assert f"--config {tmp_path / 'calibrate-surface.toml'}" in surface.fix
    latency = got["fragment calibrate-latency.toml"]
    assert latency.verdict == WARN and "45.0 days old; merged" in latency.measured
    assert "recalibrate" in latency.fix
    assert got["fragment calibrate-broken.toml"].verdict == FAIL


def test_no_fragment_at_all_is_a_warning_naming_the_commands_that_write_them(tmp_path):
    rows = Rows()
    fragment_rows(load(), rows, tmp_path)
    (row,) = rows
    assert row.verdict == WARN and "rig calibrate tool, surface and latency" in row.fix


def _checkpoint(tmp_path):
    from inference import checkpoint, models
    from inference.data import Preprocessing
    from inference.train import TrainConfig, build_checkpoint

    ckpt = tmp_path / "small.pt"  # a random-init resnet2d-s: cheap, estimates near 0 N
    config = TrainConfig(data=["d"], model="resnet2d-s", out=str(ckpt), p=1)
    state = models.build("resnet2d-s", history=1).state_dict()
    checkpoint.save(build_checkpoint(config, state, "depth1", Preprocessing(), [], [], {}), ckpt)
    return ckpt


def test_an_estimator_checkpoint_is_loaded_and_makes_an_estimate_from_the_configured_shape(
    tmp_path,
):
    rows = Rows()
    estimator_rows(load(overrides={"oct": {"shape": [32, 32, 108]}}), rows, _checkpoint(tmp_path))
    got = _rows_by_check(rows)
    assert (
        got["checkpoint loads"].verdict == OK and "resnet2d-s" in got["checkpoint loads"].measured
    )
    fits = got["fits [oct] shape (32, 32, 108)"]
    assert fits.verdict == OK and fits.measured.startswith("an estimate (")


@pytest.mark.parametrize("content", [b"not a zip", b"PK\x05\x06" + bytes(18)])
def test_a_file_that_is_no_checkpoint_fails_the_load_check_naming_it(tmp_path, content):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(content)
    rows = Rows()
    estimator_rows(load(), rows, bad)
    (row,) = rows
    assert row.verdict == FAIL and "bad.pt" in row.measured

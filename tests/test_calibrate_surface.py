"""`rig calibrate surface`: the onset and plane fits on their own, the command on the mock rig
against its hidden surface (height within 20 um, tilt within 0.2 deg), and the approach and
trajectories following a tilted [session] surface."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from mocks.truth import open_truth
from rig import cli
from rig.calibrate.surface import fit_plane, joint_onsets, onset, pattern, tilt_of
from rig.config import load
from rig.geometry import surface_normal
from tests._session_helpers import ChildMockRig

SLACK = {"safety": {"wrench_stale_periods": 1000, "volume_stale_periods": 120}}


def tilt_error_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, float(surface_normal(a) @ surface_normal(b)))))


def test_the_pattern_is_the_centre_and_a_circle():
    p = pattern(7, 1.4)
    assert np.allclose(p[0], 0) and np.allclose(np.hypot(p[1:, 0], p[1:, 1]), 1.4)


def test_a_plane_through_points_gives_back_its_height_and_tilt():
    n = surface_normal((0.8, -0.6))
    xy = pattern(7, 1.4)
    z = -67.3 - (n[0] * xy[:, 0] + n[1] * xy[:, 1]) / n[2]
    coef, resid, _ = fit_plane(np.column_stack([xy, z]))
    assert coef[0] == pytest.approx(-67.3) and np.abs(resid).max() < 1e-12
    assert np.allclose(tilt_of(coef[1], coef[2]), (0.8, -0.6), atol=1e-9)


def test_the_onset_of_a_power_law_force_is_found_below_the_threshold_depth():
    s = np.arange(0.0, 0.5, 0.025)
    f = 0.25 * np.maximum(0, s - 0.1234) ** 1.35
    s0, info = onset(s, f, 1e-4)
    assert s0 == pytest.approx(0.1234, abs=1e-4) and info["n"] == pytest.approx(1.35, abs=0.01)
    # three points share the material: the joint fit finds every onset
    datas = [(s + d, 0.25 * np.maximum(0, s - 0.1234) ** 1.35, 1e-4) for d in (0, 0.01, -0.02)]
    s0s, shared = joint_onsets(datas, [0.12, 0.13, 0.1])
    assert np.allclose(s0s, [0.1234, 0.1334, 0.1034], atol=1e-4)


def test_a_tilted_session_surface_is_followed_by_the_approach_and_measured_along_its_normal():
    from rig.procedure import Procedure

    cfg = load(overrides={"session": {"surface_tilt_deg": [2.0, -1.0]}})

    class Parts:  # the parts Procedure reads at construction, no device opened
        hexapod = None
        sensor = None

    class Safety:
        latch = None

    proc = Procedure(cfg, Parts(), Safety(), None, ".", "t")
    proc.reference_tip = proc.geometry.tip([0, 0, cfg["session"]["surface_z_mm"], 0, 0, 0])
    n = surface_normal((2.0, -1.0))
    for dx, dy in [(1.0, 0.0), (0.0, -1.5)]:
        p = proc.surface_point(dx, dy)
        assert abs((p - proc.reference_tip) @ n) < 1e-12  # on the tilted plane
    assert proc.depth_scale((0, 0, 0)) == pytest.approx(1 / n[2])


def test_the_command_refuses_a_seed_without_mock(capsys):
    assert cli.main(["calibrate", "surface", "--seed", "3"]) == 2
    assert "--seed needs --mock" in capsys.readouterr().err


def test_the_writer_stores_the_calibrations_as_a_dated_root_attribute(tmp_path):
    import h5py

    from recorder.layout import ATTRS_ADDED_IN_MINOR, SCHEMA_MINOR
    from recorder.writer import ExperimentWriter

    cal = {"surface": {"date_utc": "2026-12-15T20:00:00+00:00", "surface_z_mm": -12.3}}
    w = ExperimentWriter(tmp_path / "e.h5", session_id="s", experiment_index=0,
                         rig_config_text="", trajectory_json="{}", software_version="0",
                         calibration_json=cal)  # fmt: skip
    w.close("complete")
    with h5py.File(tmp_path / "e.h5", "r") as f:
        import json

        assert json.loads(f.attrs["calibration"]) == cal
        assert f.attrs["schema_minor"] == SCHEMA_MINOR >= ATTRS_ADDED_IN_MINOR["calibration"]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """`rig calibrate surface --mock` as the lab runs it, against the default hidden surface."""
    tmp = tmp_path_factory.mktemp("cal-surface")
    mock = ChildMockRig(tmp, mock={})
    try:
        cfg_path = tmp / "rig.toml"
        import tomli_w

        from mocks.rig import config_overrides

        cfg_path.write_text(tomli_w.dumps({**config_overrides(mock.endpoints), **SLACK}))
        out = tmp / "surface.toml"
        rc, err = _run_against(cfg_path, out)
    finally:
        mock.close()
    return {"rc": rc, "err": err, "out": out, "truth": open_truth(mock.truth_path).attrs}


def _run_against(cfg_path, out) -> tuple[int, str]:
    """The command's own path (no --mock: the mock is already running, as a real rig would)."""
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli.main(["calibrate", "surface", "--config", str(cfg_path), "--out", str(out)])
    return rc, err.getvalue()


def test_on_the_mock_the_surface_matches_the_hidden_height_and_tilt(calibrated):
    assert calibrated["rc"] == 0, calibrated["err"]
    frag = tomllib.loads(calibrated["out"].read_text())["session"]
    truth = calibrated["truth"]
    dz_um = 1e3 * (frag["surface_z_mm"] - truth["surface_z_mm"])
    tilt = tilt_error_deg(frag["surface_tilt_deg"], truth["surface_tilt_deg"])
    print(f"surface: height error {dz_um:+.1f} um, tilt error {tilt:.3f} deg "
          f"(believed: {1e3 * (-12.0 - truth['surface_z_mm']):+.0f} um, "
          f"{tilt_error_deg((0, 0), truth['surface_tilt_deg']):.2f} deg)")  # fmt: skip
    assert abs(dz_um) < 20
    assert tilt < 0.2


def test_the_fragment_merges_into_a_valid_config_with_its_png(calibrated):
    cfg = load(calibrated["out"])
    frag = tomllib.loads(calibrated["out"].read_text())["session"]
    assert cfg["session"]["surface_tilt_deg"] == frag["surface_tilt_deg"]
    assert calibrated["out"].read_text().startswith("# rig calibrate surface, 20")
    assert calibrated["out"].with_suffix(".png").stat().st_size > 1000

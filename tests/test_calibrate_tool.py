"""`rig calibrate tool`: the fit on its own, its refusals, and on the mock rig against the hidden
truth (mass within 1 %, centre of mass within 0.5 mm, mounting rotation within 0.2 deg), with
the out-of-contact tip force over a fresh orientation sweep before and after."""

from __future__ import annotations

import numpy as np
import pytest

from mocks.truth import open_truth
from mocks.world import tool_gravity_wrench
from recorder.transform import pi_rotation
from rig import cli
from rig.calibrate import tool as tc
from rig.calibrate.motion import CalibrationError, CalibrationRig, Collector
from rig.calibrate.steps import apply_tool, run_on
from rig.config import ConfigError, load
from tests._session_helpers import ChildMockRig

TRUE = {
    "needle_axis": [0.0, 0.0, -1.0], "needle_length_mm": 40.0, "sensor_offset_mm": [0, 0, -15.0],
    "mass_kg": 0.0138, "com_mm": [1.0, -2.0, -20.0], "sensor_rotation_deg": [1.0, -0.8, 0.8],
}  # fmt: skip
BIAS = np.array([0.01, -0.02, 0.015, 1e-3, -2e-3, 5e-4])
NOISE = np.array([1e-4] * 3 + [1e-6] * 3)
# a shared CI CPU can starve a receive thread for > 100 ms: the watchdogs get 2 s here (the
# safety path is otherwise the session's own)
SLACK = {"safety": {"wrench_stale_periods": 1000, "volume_stale_periods": 120}}


def angle_deg(a_deg, b_deg) -> float:
    r = pi_rotation(a_deg).T @ pi_rotation(b_deg)
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def synthetic(uvw, noise=None, seed=0):
    """Pose means from the mock world's own gravity model (not the fit's), plus bias and noise."""
    w = np.array([tool_gravity_wrench(TRUE, [0, 0, 0, *o]) for o in uvw]) + BIAS
    if noise is not None:
        w = w + np.random.default_rng(seed).standard_normal(w.shape) * noise
    return w


def test_the_fit_recovers_mass_com_rotation_and_bias_exactly_from_noise_free_wrenches():
    uvw = tc.orientations(16, [9, 9, 9])
    fit = tc.fit_tool(uvw, synthetic(uvw), NOISE)
    assert fit.mass_kg == pytest.approx(TRUE["mass_kg"], rel=1e-9)
    assert np.allclose(fit.com_mm, TRUE["com_mm"], atol=1e-6)
    assert angle_deg(fit.rotation_deg, TRUE["sensor_rotation_deg"]) < 1e-6
    assert np.allclose(fit.bias, BIAS, atol=1e-9)
    assert fit.condition < 100 and fit.rms_ratio < 1e-3


def test_a_linear_drift_is_fitted_through_the_reference_knots():
    uvw = np.vstack([[0, 0, 0], tc.orientations(8, [9, 9, 9])[:4], [0, 0, 0],
                     tc.orientations(8, [9, 9, 9])[4:], [0, 0, 0]])  # fmt: skip
    t = np.arange(len(uvw)) * 4e9
    ref = np.array([True] + [False] * 4 + [True] + [False] * 4 + [True])
    drift = np.outer(t / t[-1], [2e-3, -1e-3, 1e-3, 2e-5, 0, -1e-5])  # 2 mN over the sweep
    w = synthetic(uvw) + drift
    hats = tc.hat_matrix(t, t[ref])
    fit = tc.fit_tool(uvw, w, NOISE, hats=hats)
    assert angle_deg(fit.rotation_deg, TRUE["sensor_rotation_deg"]) < 1e-6
    assert fit.mass_kg == pytest.approx(TRUE["mass_kg"], rel=1e-9)
    assert fit.rms_ratio < 1e-3
    unfitted = tc.fit_tool(uvw, w, NOISE)  # a constant bias cannot explain the drift
    assert unfitted.rms_ratio > 3


def test_orientations_alternate_so_a_slow_drift_cannot_pass_for_a_tilt():
    """Consecutive orientations point far apart (van der Corput order), not around the circle:
    a linear drift of 2 mN over the sweep, not fitted, moves the rotation by little."""
    uvw = tc.orientations(16, [9, 9, 9])
    step = np.linalg.norm(np.diff(uvw[:, :2], axis=0), axis=1)
    assert step.min() > 9.0  # degrees of tilt between one pose and the next
    drift = np.outer(np.linspace(0, 1, len(uvw)), [2e-3, -1e-3, 1e-3, 2e-5, 0, -1e-5])
    fit = tc.fit_tool(uvw, synthetic(uvw) + drift, NOISE)
    around = uvw[np.argsort(np.arctan2(uvw[:, 1], uvw[:, 0]))]
    circ = tc.fit_tool(around, synthetic(around) + drift, NOISE)
    err = angle_deg(fit.rotation_deg, TRUE["sensor_rotation_deg"])
    assert err < 0.5 * angle_deg(circ.rotation_deg, TRUE["sensor_rotation_deg"])


def test_orientations_that_barely_differ_are_refused_with_the_condition_number():
    uvw = tc.orientations(16, [0.01, 0.01, 0.0])
    fit = tc.fit_tool(uvw, synthetic(uvw, NOISE), NOISE)
    with pytest.raises(CalibrationError, match=r"condition number .* too few or too similar"):
        tc.check_fit(fit, 1000.0, 4.0, 0.01)


def test_too_few_orientations_are_refused():
    with pytest.raises(CalibrationError, match="3 orientations; at least 4"):
        tc.fit_tool(tc.orientations(3, [9, 9, 9]), np.zeros((3, 6)), NOISE)
    with pytest.raises(ConfigError, match="calibrate.tool_poses"):
        load(overrides={"calibrate": {"tool_poses": 3}})


def test_a_pose_in_contact_is_refused_by_name():
    uvw = tc.orientations(16, [9, 9, 9])
    w = synthetic(uvw, NOISE)
    w[5, :3] += [0.0, 0.0, 0.05]  # 50 mN: the tip rests on something at pose 5
    fit = tc.fit_tool(uvw, w, NOISE)
    with pytest.raises(CalibrationError, match=r"pose 5 .* touches something"):
        tc.check_fit(fit, 1000.0, 4.0, 0.01)


def test_a_residual_far_above_the_noise_is_refused():
    uvw = tc.orientations(16, [9, 9, 9])
    fit = tc.fit_tool(uvw, synthetic(uvw, 10 * NOISE), NOISE)  # the sensor is 10x noisier
    with pytest.raises(CalibrationError, match=r"residual RMS is .* x the noise"):
        tc.check_fit(fit, 1000.0, 4.0, 0.01)


def test_the_command_refuses_truth_without_mock_before_connecting(tmp_path, capsys):
    rc = cli.main(["calibrate", "tool", "--truth", str(tmp_path / "t.h5")])
    assert rc == 2 and "--truth needs --mock" in capsys.readouterr().err


# --- on the mock rig, against its hidden truth ---------------------------------------------------

SWEEP = [(0, 0, 0), (9, 0, 9), (-9, 9, 0), (0, -9, -9), (9, 9, 0), (-9, -9, 9)]


def tip_force_over(rig: CalibrationRig, sweep=SWEEP) -> np.ndarray:
    """The live |tip force| (the safety path's chain, tared at the first pose) at each pose."""
    proc, h = rig.procedure, rig.cfg["calibrate"]["tool_height_mm"]
    out = []
    for i, o in enumerate(sweep):
        pose = proc.pose_above_point(0, 0, o, h)
        rig.move(pose)
        rig.settle()
        if i == 0:
            proc.tare(pose)
        with Collector().attached(rig.fanout) as col:
            rig.average(1.0)
        out.append(float(np.linalg.norm(np.mean(col.tips, axis=0))))
    return np.array(out)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal-tool")
    mock = ChildMockRig(tmp, mock={})  # the default hidden truth, unlike the stack's [tool]
    try:
        cfg = mock.config().replace(**SLACK)
        believed = cfg["tool"].to_dict()
        with CalibrationRig.open(cfg) as rig:
            new_cfg, results = run_on(rig, ["tool"])
            after = tip_force_over(rig)
            apply_tool(rig, believed)
            before = tip_force_over(rig)
            rig.close()
    finally:
        mock.close()
    return {"cfg": new_cfg, "results": results, "truth": open_truth(mock.truth_path).attrs,
            "before": before, "after": after, "noise": results["tool"][1].sample_std[0]}  # fmt: skip


def test_on_the_mock_the_fit_matches_the_hidden_truth(calibrated):
    fit, _ = calibrated["results"]["tool"]
    truth = calibrated["truth"]
    print(f"\ntool: mass {100 * (fit.mass_kg / truth['tool_mass_kg'] - 1):+.3f} %, centre of mass "
          f"{np.linalg.norm(fit.com_mm - truth['tool_com_mm']):.3f} mm, rotation "
          f"{angle_deg(fit.rotation_deg, truth['sensor_rotation_deg']):.3f} deg off the truth")  # fmt: skip
    assert abs(fit.mass_kg / truth["tool_mass_kg"] - 1) < 0.01
    assert np.linalg.norm(fit.com_mm - truth["tool_com_mm"]) < 0.5
    assert angle_deg(fit.rotation_deg, truth["sensor_rotation_deg"]) < 0.2
    # and the believed [tool] was off by the realistic errors
    t = load()["tool"]
    assert abs(t["mass_kg"] / truth["tool_mass_kg"] - 1) > 0.1
    assert angle_deg(t["sensor_rotation_deg"], truth["sensor_rotation_deg"]) > 1.0


def test_on_the_mock_the_calibrated_tip_force_out_of_contact_stays_within_3_noise(calibrated):
    before, after, noise = calibrated["before"], calibrated["after"], calibrated["noise"]
    print(f"out of contact |F_tip| max: before {1e3 * before.max():.2f} mN, after "
          f"{1e3 * after.max():.2f} mN (noise {1e3 * noise:.2f} mN per sample)")  # fmt: skip
    assert after.max() <= 3 * noise
    assert after.max() < before.max()


def test_the_fit_is_applied_to_the_config_and_stored_as_dated_attributes(calibrated):
    fit, _ = calibrated["results"]["tool"]
    t = calibrated["cfg"]["tool"]
    assert t["mass_kg"] == pytest.approx(fit.mass_kg, rel=1e-5)
    attrs = calibrated["results"]["attrs"]["tool"]
    assert attrs["date_utc"].startswith("20") and attrs["poses"] == len(fit.uvw)
    assert attrs["condition"] == pytest.approx(fit.condition)


def test_orientations_outside_the_workspace_are_refused_before_anything_moves():
    """Every calibration pose passes the trajectory's workspace check first (no device moved)."""
    from rig.fanout import StreamFanout
    from rig.safety import StopLatch

    moved: list = []

    class Hexapod:
        def limits(self):
            return [-50.0] * 6, [50.0] * 6  # the controller's travel: wider than [hexapod]

        def move(self, pose):
            moved.append(pose)

    class Devices:
        hexapod, sensor, oct = Hexapod(), None, None

    class Safety:
        latch, chain = StopLatch(lambda: None), None

    cfg = load(overrides={"calibrate": {"tool_range_deg": [15.0, 0.0, 0.0]}})
    rig = CalibrationRig(cfg, Devices(), Safety(), StreamFanout(None))
    rig.procedure.reference_tip = rig.procedure.geometry.tip([0, 0, -12.0, 0, 0, 0])
    with pytest.raises(CalibrationError, match=r"calibrate tool pose 0: .*workspace max.* U = 15"):
        tc.plan_sweep(rig)
    assert moved == []
    rig.close()

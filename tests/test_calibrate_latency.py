"""`rig calibrate latency`: the lag fit on its own, the command on the mock rig (the hidden 4 ms
recovered within 1 ms), and a session calibrated before its first experiment: the latency in
its file's attributes, and its labels closer to the truth than the uncalibrated ones."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from drivers.timing import SendTimeFit
from mocks.truth import open_truth
from recorder import open_experiment
from rig import cli
from rig.calibrate.latency import fit_lag
from tests._session_helpers import FAST, NO_LIMIT, ChildMockRig, interp_rows, merged, run_session

SLACK = {"safety": {"wrench_stale_periods": 1000, "volume_stale_periods": 120}}


def test_the_lag_of_a_delayed_signal_is_found_to_a_fraction_of_a_frame():
    t_pose = np.arange(0, 8e9, 40e6).astype(np.int64)  # POS? at 25 Hz
    travel = 0.8 + 0.3 * np.sin(2 * np.pi * 0.5 * t_pose * 1e-9)
    t_vol = np.arange(0.1e9, 7.9e9, 1e9 / 60).astype(np.int64)
    lag = 0.0043
    d = 0.8 + 0.3 * np.sin(2 * np.pi * 0.5 * (t_vol * 1e-9 - lag))
    signal = 120 + 40 * d + 3 * d**2 + np.random.default_rng(1).normal(0, 0.05, len(t_vol))
    fit = fit_lag(t_vol, signal, t_pose, travel, 0.04, 1 / 60)
    assert fit.lag_s == pytest.approx(lag, abs=2e-4)
    assert fit.r2 > fit.r2_at_zero


def test_a_lag_at_the_edge_of_the_search_is_refused():
    from rig.calibrate.motion import CalibrationError

    t_pose = np.arange(0, 8e9, 40e6).astype(np.int64)
    travel = np.sin(2 * np.pi * 0.5 * t_pose * 1e-9)
    t_vol = np.arange(0.2e9, 7.8e9, 1e9 / 60).astype(np.int64)
    signal = np.sin(2 * np.pi * 0.5 * (t_vol * 1e-9 - 0.1))  # 100 ms late
    with pytest.raises(CalibrationError, match="edge of"):
        fit_lag(t_vol, signal, t_pose, travel, 0.04, 1 / 60)


def mock_send_shift_s(truth, frames, fit_args) -> tuple[float, float]:
    """How far the OCT mock's own send delay moves the lag the calibration finds: (shift, median
    send delay), in s.

    The mock sends frame k at t_send = its window's end + a transport delay + however late its
    sender woke (a loaded host makes every frame late; a starved one keeps it up to its 0.5 s
    backlog behind). The stack times a volume by the lower envelope of its receive times
    (drivers.timing.SendTimeFit) minus half a period (drivers/oct/stream.py), so a send delay
    that every frame has is indistinguishable from acquisition time: a real adapter's is what
    `[oct] latency_offset_ns` absorbs, and the calibration rightly recovers hidden latency + it.
    Its floor is not enough: when the lateness changes within the envelope's 10 s the line
    tilts (up to its 1000 ppm) and stamps drift by several ms. So the truth's emission times are
    put through that same envelope (what a receiver with no delay of its own would stamp), and
    the lag fit is run on those stamps and on the true mid times, with the calibration's own
    volumes, signal and poses: the difference is the mock's share of the recovered lag. What
    the stack adds (its receive side, its pose stamps) stays in the comparison."""
    fi, mid, send = truth["oct/frame_index"], truth["oct/t_mid_ns"], truth["oct/t_send_ns"]
    half = float(np.median(np.diff(mid) / np.diff(fi))) / 2  # host ns (the mock's clock drifts)
    env = SendTimeFit(int(half))  # as drivers.oct.stream.StreamGrabber builds it (gate: half)
    end = (mid + half).astype(np.int64)  # the true end of each window, host ns
    line = np.array([env.update(int(x), int(y)) for x, y in zip(end, send, strict=True)])
    idx = np.searchsorted(fi, frames)
    assert np.array_equal(fi[np.minimum(idx, len(fi) - 1)], frames)  # every volume was sent
    true_mid = mid[idx]
    mock_mid = true_mid + (line[idx] - end[idx])
    shift = fit_lag(mock_mid, *fit_args).lag_s - fit_lag(true_mid, *fit_args).lag_s
    return shift, float(np.median(send[idx] - end[idx])) * 1e-9


def test_on_the_mock_the_command_recovers_the_hidden_latency(tmp_path, monkeypatch):
    from rig.calibrate import latency, steps

    cfg = tmp_path / "rig.toml"
    import tomli_w

    cfg.write_text(tomli_w.dumps(SLACK))
    seen = {}

    def run_latency(rig):  # its result keeps the volumes the fit used (frame index, stamp)
        seen["res"] = res = real_run_latency(rig)
        return res

    def spy_fit_lag(t_vol, *rest):  # the signal, the poses and the travel the fit was given
        seen["fit_args"] = rest
        return fit_lag(t_vol, *rest)

    real_run_latency = steps.run_latency
    monkeypatch.setattr(steps, "run_latency", run_latency)
    monkeypatch.setattr(latency, "fit_lag", spy_fit_lag)
    out, truth = tmp_path / "latency.toml", tmp_path / "truth.h5"
    rc = cli.main(["calibrate", "latency", "--mock", "--config", str(cfg), "--truth", str(truth),
                   "--seed", "5", "--out", str(out)])  # fmt: skip
    assert rc == 0
    got = tomllib.loads(out.read_text())["oct"]["latency_offset_ns"]
    t = open_truth(truth)
    hidden = t.attrs["oct_latency_ns"]
    frames = np.asarray(seen["res"].collector.volume_frame)
    shift_s, median_s = mock_send_shift_s(t, frames, seen["fit_args"])
    want = hidden + shift_s * 1e9
    print(
        f"latency: hidden {hidden / 1e6:.3f} ms, recovered {-got / 1e6:.3f} ms; the mock's send "
        f"delay (median {median_s * 1e3:.3f} ms) moves it by {shift_s * 1e3:+.3f} ms: off by "
        f"{(-got - want) / 1e6:+.3f} ms"
    )
    # held to what the mock did: the hidden latency plus the mock's share (mock_send_shift_s).
    # 0.00-0.15 ms on a quiet host, up to 0.64 ms in a slow spell of a loaded one (the poses
    # are host receive times too; docs/calibration.md): 1 ms is 1/17 of a frame, a quarter of
    # the latency it corrects
    assert abs(-got - want) < 1_000_000
    assert out.with_suffix(".png").exists()


def _label_mae_mn(e, truth, lag_ns: int) -> float:
    """Labels recomputed from the file's own tip forces at (volume time + lag), against the
    true tip force at the moment each volume really shows."""
    idx = np.searchsorted(truth["oct/frame_index"], e["oct/frame_index"])
    shown = truth["oct/t_mid_ns"][idx] - truth.attrs["oct_latency_ns"]
    true = np.linalg.norm(
        interp_rows(shown.astype(float), truth["tip/t_ns"].astype(float), truth["tip/force"]),
        axis=1,
    )
    t_vol = e["oct/t_ns"].astype(float) + lag_ns
    label = np.linalg.norm(
        interp_rows(t_vol, e["force/t_ns"].astype(float), e["force/tip"]), axis=1
    )
    inside = (t_vol > e["force/t_ns"][0]) & (t_vol < e["force/t_ns"][-1])
    return 1000 * float(np.mean(np.abs(label[inside] - true[inside])))


def test_a_session_calibrated_before_its_first_experiment_stores_it_and_labels_better(tmp_path):
    rig = ChildMockRig(tmp_path, mock={})
    try:  # the Session that `rig session --calibrate latency` builds
        s = run_session(rig, tmp_path / "s", duration_s=4.0, seed=3,
                        overrides=merged(FAST, NO_LIMIT, SLACK), calibrate=["latency"])  # fmt: skip
    finally:
        rig.close()
    truth = open_truth(rig.truth_path)
    assert s.results[0].status == "complete"
    with open_experiment(s.results[0].path) as e:
        stored = e.calibration
        lag_ns = -int(s.cfg["oct"]["latency_offset_ns"])  # the offset the session applied
        after = _label_mae_mn(e, truth, 0)
        before = _label_mae_mn(e, truth, lag_ns)  # as the uncalibrated stack would have labelled
    assert stored["latency"]["latency_offset_ns"] == -lag_ns != 0
    assert e.attrs["rig_config"] and f"latency_offset_ns = {-lag_ns}" in e.attrs["rig_config"]
    assert stored["latency"]["date_utc"].startswith("20")
    print(f"label MAE against the truth: {before:.2f} mN uncalibrated, {after:.2f} mN calibrated")
    assert after < before


def test_an_unknown_calibration_is_refused_and_the_tool_goes_first():
    from rig.calibrate.motion import CalibrationError
    from rig.calibrate.steps import check_kinds

    assert check_kinds(["latency", "tool"]) == ["tool", "latency"]
    with pytest.raises(CalibrationError, match=r"\['gyro'\] unknown"):
        check_kinds(["tool", "gyro"])


@pytest.mark.parametrize(
    "flags, says",
    [
        (["--calibrate", "tool,gyro"], "--calibrate tool,gyro: ['gyro'] unknown"),
        (["--calibrate", "tool", "--no-sensor"], "--calibrate needs the force sensor"),
    ],
)
def test_rig_session_refuses_an_unknown_calibration_before_anything_connects(
    tmp_path, capsys, flags, says
):
    rc = cli.main(["session", "--mock", "--out", str(tmp_path), *flags])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("rig session: ") and says in err and err.count("\n") == 1
    assert not any(tmp_path.iterdir())  # nothing started, nothing written

"""`rig study` end to end on tiny synthetic experiments: folds by experiment, the cached and
resumable runs, parallel jobs giving the same results, the report's tables and tests."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rig.study import report, runs
from rig.study.oracle import branch_states
from tests._model_data import write_experiments

MODELS = ("resnet2d-s", "cgru-resnet2d")
SETTINGS = runs.Settings(models=MODELS, folds=2, seeds=1, max_steps=3, p=3, batch=4)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("study-data") / "exps"
    write_experiments(folder, count=4, n=16)
    return folder


@pytest.fixture(scope="module")
def serial(data, tmp_path_factory) -> runs.Study:
    study = runs.plan([str(data)], SETTINGS, tmp_path_factory.mktemp("serial"))
    runs.run_all(study, jobs=1, threads=1, log=lambda s: None)
    return study


def _predictions(study: runs.Study) -> dict:
    out = {}
    for run in study.runs:
        with np.load(study.run_dir(run) / runs.PREDICTIONS) as z:
            out[run.name] = {k: z[k] for k in z.files}
    return out


def test_folds_hold_whole_experiments_each_held_out_once(data, tmp_path):
    from rig.commands.train import held_out_fold

    study = runs.plan([str(data)], runs.Settings(models=MODELS, folds=3), tmp_path)
    tests = [set(te) for _, te in study.folds]
    assert set().union(*tests) == set(study.data)  # every experiment is held out ...
    assert sum(len(t) for t in tests) == len(study.data)  # ... in exactly one fold
    for k, (train, test) in enumerate(study.folds):
        assert not set(train) & set(test) and set(train) | set(test) == set(study.data)
        # the same split as `rig train --folds K --fold k` makes from the same files
        assert held_out_fold(study.data, 3, k) == (train, test)


def test_each_run_is_evaluated_on_its_held_out_experiments_only(serial):
    preds = _predictions(serial)
    for run in serial.runs:
        m = json.loads((serial.run_dir(run) / runs.METRICS).read_text())
        held = {serial.ids[p] for p in run.test}
        assert set(preds[run.name]["experiment"].tolist()) == held
        assert not held & set(m["train_experiments"])  # never trained on what it is scored on
        assert m["steps"] == 3 and m["metrics"]["n"] == len(preds[run.name]["y"])
        # windows of p = 3 inside one 16-frame experiment: 14 labelled frames each
        assert len(preds[run.name]["y"]) == 14 * len(held)
        assert np.all(preds[run.name]["frame"] >= SETTINGS.p - 1)


def test_a_finished_study_is_skipped_and_a_half_written_run_is_redone(serial):
    first = serial.runs[0]
    d = serial.run_dir(first)
    kept = {r.name: (serial.run_dir(r) / runs.METRICS).stat().st_mtime_ns for r in serial.runs}
    before = _predictions(serial)[first.name]
    # a run killed half-way: no metrics.json, a broken checkpoint
    (d / runs.METRICS).unlink()
    (d / runs.CHECKPOINT).write_bytes(b"half a checkpoint")
    lines: list[str] = []
    runs.run_all(serial, jobs=1, threads=1, log=lines.append)
    assert "3 finished, 1 to run" in lines[0]
    for r in serial.runs[1:]:  # the finished ones were not touched
        assert (serial.run_dir(r) / runs.METRICS).stat().st_mtime_ns == kept[r.name]
    after = _predictions(serial)[first.name]
    np.testing.assert_array_equal(after["yhat"], before["yhat"])  # redone: the same result
    lines.clear()
    runs.run_all(serial, jobs=1, threads=1, log=lines.append)
    assert "4 finished, 0 to run" in lines[0]


def test_two_parallel_jobs_give_the_results_of_one(serial, data, tmp_path):
    from dataclasses import replace

    # one model's two folds at once (a run's settings do not include the other models)
    study = runs.plan([str(data)], replace(SETTINGS, models=MODELS[1:]), tmp_path)
    runs.run_all(study, jobs=2, threads=1, log=lambda s: None)
    a, b = _predictions(serial), _predictions(study)
    assert len(b) == 2 and set(b) < set(a)
    for name in b:
        for k in ("experiment", "frame", "y", "yhat"):
            np.testing.assert_array_equal(a[name][k], b[name][k], err_msg=f"{name} {k}")


def test_a_finished_run_with_other_settings_is_refused(serial, data):
    other = runs.plan([str(data)], runs.Settings(models=MODELS, folds=2, max_steps=4, p=3,
                                                 batch=4), serial.out)  # fmt: skip
    with pytest.raises(runs.StudyError, match="other settings"):
        runs.run_all(other, jobs=1, threads=1, log=lambda s: None)


def test_report_tables_and_wilcoxon_match_the_predictions(serial):
    from scipy.stats import wilcoxon

    rep = report.write(serial.out, list(MODELS), plots=True)
    md = (serial.out / "study.md").read_text()
    assert json.loads((serial.out / "study.json").read_text())["models"].keys() == set(MODELS)
    preds = _predictions(serial)
    errs = {}
    for m in MODELS:
        rows = [preds[r.name] for r in serial.runs if r.model == m]
        y = np.concatenate([r["y"] for r in rows])
        yhat = np.concatenate([r["yhat"] for r in rows])
        keys = [(e, f) for r in rows for e, f in zip(r["experiment"], r["frame"], strict=True)]
        errs[m] = dict(zip(keys, np.abs(yhat - y), strict=True))
        maes = [json.loads((serial.run_dir(r) / runs.METRICS).read_text())["metrics"]["mae_mN"]
                for r in serial.runs if r.model == m]  # fmt: skip
        s = rep["models"][m]
        assert s["mae_mN"]["mean"] == pytest.approx(np.mean(maes))
        assert s["mae_mN"]["sd"] == pytest.approx(np.std(maes, ddof=1))
        assert f"| {m} | {s['class']} | 2 | {s['mae_mN']['mean']:.2f} ± " in md
    assert rep["models"]["resnet2d-s"]["class"] == "2D"
    assert rep["models"]["cgru-resnet2d"]["class"] == "2D+t"
    # the paper's dataset A figures stand beside each model it reports (tables 2-4)
    assert rep["models"]["resnet2d-s"]["paper"] == {
        "mae_mN": 30.7,
        "rel_mae": 0.110,
        "pearson_r": 0.9838,
    }
    assert "| 30.7 / 0.110 / 0.9838 |" in md
    common = sorted(set(errs[MODELS[0]]) & set(errs[MODELS[1]]))
    want = wilcoxon([errs[MODELS[0]][k] for k in common], [errs[MODELS[1]][k] for k in common])
    (w,) = rep["wilcoxon"]
    assert w["n"] == len(common) == 56 and w["p_value"] == pytest.approx(want.pvalue)
    # the bias table: one row per experiment (each held out once), the mean residual in mN
    assert sorted(rep["bias"]) == sorted(serial.ids.values())
    for run in serial.runs:
        p = preds[run.name]
        for e in set(p["experiment"].tolist()):
            sel = p["experiment"] == e
            bias = float(np.mean(p["yhat"][sel] - p["y"][sel]) * 1e3)
            assert rep["bias"][e][run.model]["mean"] == pytest.approx(bias)
            assert f"| {e} | " in md
    for fig in rep["figures"]:
        assert (serial.out / fig).stat().st_size > 1000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--models", "resnet2d-s,nope"], "unknown model 'nope'"),
        (["--models", "resnet2d-s", "--folds", "5"], "--folds 5: need 2 <= K <= 4"),
        (["--models", "resnet2d-s", "--folds", "2", "--val", "2"], "--val 2: need 0 <= N < 2"),
    ],
)
def test_bad_input_is_a_one_line_usage_error(data, tmp_path, capsys, args, message):
    from rig.cli import main

    assert main(["study", "--data", str(data), "--out", str(tmp_path / "o"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_no_experiment_files_or_an_unwritable_out_is_a_usage_error(data, tmp_path, capsys):
    from rig.cli import main

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["study", "--data", str(empty), "--models", "resnet2d-s", "--out",
                 str(tmp_path / "o")]) == 2  # fmt: skip
    assert f"no experiment files (*.h5) in {empty}" in capsys.readouterr().err
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["study", "--data", str(data), "--models", "resnet2d-s", "--folds", "2",
                 "--out", str(blocker / "out")]) == 2  # fmt: skip
    assert f"--out {blocker / 'out'}: cannot write there" in capsys.readouterr().err


def test_repeated_stems_across_folders_get_distinct_ids(data, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(data, other)
    study = runs.plan([str(data), str(other)], runs.Settings(models=MODELS, folds=2), tmp_path)
    assert len(set(study.ids.values())) == 8
    assert f"{other.name}/exp-000" in study.ids.values()


def test_maxwell_branch_states_relax_as_the_world_integrates_them():
    # a step of h at t = 0.1 s, then held: q = g * dh * exp(-t / tau) after it
    t = np.arange(0, 3001) * 1_000_000  # 1 kHz for 3 s
    h = np.where(t >= 100_000_000, 1.0, 0.0)
    q = branch_states(t, h, (0.15, 0.10), (0.2, 3.0))
    after = t >= 100_000_000
    lag = (t[after] - 100_000_000) * 1e-9
    # the step lands within one 1 ms step: q jumps by g * tau/dt * (1 - e^-dt/tau)
    for i, (g, tau) in enumerate(((0.15, 0.2), (0.10, 3.0))):
        jump = g * (tau / 1e-3) * (1 - np.exp(-1e-3 / tau))
        np.testing.assert_allclose(q[after, i], jump * np.exp(-lag / tau), rtol=1e-9)


def _truth_session(folder: Path, depth_mm, label_offsets_n, n: int = 120) -> list[Path]:
    """A truth file and one experiment file per entry: each pushes to its own depth; the force
    is the mock phantom's viscoelastic law of the indentation (mocks.world) plus a preload."""
    from mocks.truth import TruthWriter
    from mocks.world import MATERIALS
    from recorder.writer import ExperimentWriter

    m, period = MATERIALS["phantom"], 16_666_667
    t = np.arange(0, len(depth_mm) * n * period, 1_000_000)
    k = t // (n * period)
    phase = (t % (n * period)) / (n * period)
    d = np.asarray(depth_mm)[k] * np.sin(np.pi * phase) ** 2
    h = d**m.n
    q = branch_states(t, h, m.g, m.tau_s)
    # a preload keeps the force > 0 when the branches go negative on unloading, so the law
    # stays linear in h and q (the world clamps at 0: no adhesion)
    force = 0.5 + m.k * (m.g_inf * h + q.sum(axis=1))
    assert force.min() > 0
    with TruthWriter(folder / "truth.h5") as tw:
        for ti, fi, di in zip(t, force, d, strict=True):
            tw.tip(int(ti), (0.0, 0.0, -fi), float(di))
        for i in range(len(depth_mm) * n):
            tw.oct_sent(i * period, i, i * period)
    files = []
    for e, offset in enumerate(label_offsets_n):
        path = folder / f"exp-{e:03d}.h5"
        w = ExperimentWriter(path, session_id="t", experiment_index=e, rig_config_text="",
                             trajectory_json='{"plan": {"orientation_deg": '
                             f'[{e}, 0, 0], "roi_offset_mm": [0, 0]}}}}', software_version="t",
                             volume_shape=(2, 2, 4))  # fmt: skip
        for i in range(e * n, (e + 1) * n):
            w.append_volume(i, i * period, i * period, np.zeros((2, 2, 4), np.uint16))
            f = float(np.interp(i * period, t, force)) + offset
            w.append_label(f, (0.0, 0.0, -f), True)
        w.close("complete")
        files.append(path)
    return files


def test_label_check_finds_an_offset_put_into_one_experiments_labels(tmp_path):
    from rig.study.labels import label_check

    files = _truth_session(tmp_path, (1.0, 1.0), (0.0, 0.025))  # exp-001's labels 25 mN high
    rows = label_check(files, tmp_path / "truth.h5")["rows"]
    assert [r["frames"] for r in rows] == [120, 120]
    assert rows[0]["label_bias_mN"] == pytest.approx(0.0, abs=1e-3)
    assert rows[1]["label_bias_mN"] == pytest.approx(25.0, abs=1e-3)
    assert rows[1]["orientation_deg"] == [1, 0, 0]


def test_window_oracle_misses_the_slow_memory_that_the_branch_states_hold(tmp_path):
    from rig.study.oracle import oracle_offsets

    files = _truth_session(tmp_path, (0.6, 1.4, 2.2, 1.0), (0.0,) * 4)
    rows = oracle_offsets(files, tmp_path / "truth.h5", p=6)["rows"]
    slow = [abs(r["window+slow"]["bias_mN"]) for r in rows]
    window = [abs(r["window"]["bias_mN"]) for r in rows]
    assert max(slow) < 0.05  # the force's whole memory: nothing left per experiment
    assert max(window) > 1.0  # a 0.1 s window: an offset on a held-out experiment


def test_a_recipe_records_its_dataset_once_and_reuses_it(tmp_path, monkeypatch):
    from dataclasses import replace

    from rig.study import recipes

    calls: list[list[str]] = []

    def fake_session(cmd):  # stands in for `rig session --mock`: writes what it would
        calls.append(cmd)
        out = Path(cmd[cmd.index("--out") + 1])
        write_experiments(out / "data", count=int(cmd[cmd.index("--experiments") + 1]), n=2)
        Path(cmd[cmd.index("--truth") + 1]).write_bytes(b"")
        return 0

    monkeypatch.setattr(recipes.subprocess, "call", fake_session)
    r = recipes.RECIPES["mock-2d"]
    data, truth = recipes.dataset(r, tmp_path)
    assert len(calls) == 1 and calls[0][3:5] == ["session", "--mock"]
    for flag, value in (("--seed", "2020"), ("--experiments", "10"), ("--trajectory", "spline"),
                        ("--calibrate", "tool,surface,latency")):  # fmt: skip
        assert calls[0][calls[0].index(flag) + 1] == value
    config = Path(calls[0][calls[0].index("--config") + 1]).read_text()
    assert "depth_max_mm = 2.5" in config  # the plans stay below the force limit
    assert recipes.dataset(r, tmp_path) == (data, truth) and len(calls) == 1  # reused
    other, _ = recipes.dataset(replace(r, seed=7), tmp_path)  # other settings: another folder
    assert other != data and len(calls) == 2
    # an interrupted recording (no dataset.json) is recorded again from scratch
    (Path(other[0]).parent / "dataset.json").unlink()
    (Path(other[0]) / "half.h5").write_bytes(b"")
    assert recipes.dataset(replace(r, seed=7), tmp_path)[0] == other and len(calls) == 3
    assert not (Path(other[0]) / "half.h5").exists()
    # a recording that stopped short is refused and left unmarked
    monkeypatch.setattr(recipes, "_incomplete", lambda data, n: "exp-003.h5: status 'stopped'")
    with pytest.raises(recipes.RecordingFailed, match="exp-003.h5: status 'stopped'"):
        recipes.dataset(replace(r, seed=8), tmp_path)
    key = recipes.dataset_key(replace(r, seed=8))
    assert len(calls) == 4 and not (tmp_path / f"mock-2d-{key}" / "dataset.json").exists()


def test_maxwell_branch_states_on_an_uneven_grid_match_the_even_grid_filter():
    rng = np.random.default_rng(3)
    t = np.arange(0, 2000) * 1_000_000
    h = np.cumsum(rng.normal(0, 0.01, len(t))).clip(0, None)
    even = branch_states(t, h, (0.15, 0.10), (0.2, 3.0))
    t2 = t.copy()
    t2[-1] += 1  # one uneven step: the step-by-step recursion
    uneven = branch_states(t2, h, (0.15, 0.10), (0.2, 3.0))
    np.testing.assert_allclose(uneven[:-1], even[:-1], rtol=1e-9, atol=1e-12)


def test_a_second_study_in_the_same_folder_is_refused_while_the_first_runs(data, tmp_path):
    import os
    import subprocess
    import sys

    study = runs.plan([str(data)], SETTINGS, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / ".lock").write_text(str(holder.pid))
        with pytest.raises(runs.StudyError, match=f"another rig study \\(pid {holder.pid}\\)"):
            runs.run_all(study, jobs=1, threads=1, log=lambda s: None)
    finally:
        holder.kill()
        holder.wait()
    # its process gone, the lock is stale: taken over, and released after
    assert (tmp_path / ".lock").read_text() == str(holder.pid)
    with runs._folder_lock(tmp_path):
        assert (tmp_path / ".lock").read_text() == str(os.getpid())
    assert not (tmp_path / ".lock").exists()


def test_only_a_stateful_models_runs_carry_and_pass_the_tbptt_length(data, tmp_path):
    """Runs of the other models keep the key they had before the setting existed."""
    settings = runs.Settings(models=("cgru-resnet2d", "cgru-resnet2d-stream"), folds=2, tbptt=5)
    study = runs.plan([str(data)], settings, tmp_path)
    specs = {r.model: runs.run_spec(study, r) for r in study.runs if r.fold == 0}
    window, stream = specs["cgru-resnet2d"], specs["cgru-resnet2d-stream"]
    assert "tbptt" not in window["key"] and stream["key"]["tbptt"] == 5
    before = runs.plan([str(data)], runs.Settings(models=("cgru-resnet2d",), folds=2), tmp_path)
    assert runs.run_spec(before, before.runs[0])["digest"] == window["digest"]
    cmd = runs.train_command(stream, tmp_path)
    assert cmd[cmd.index("--tbptt") + 1] == "5"
    assert "--tbptt" not in runs.train_command(window, tmp_path)

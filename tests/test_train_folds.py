"""`rig train --folds K --fold I`: the held-out fold never reaches training."""

from __future__ import annotations

import subprocess
import sys

import pytest
from _model_data import write_experiments

from inference.checkpoint import load_checkpoint


def rig(*args, cwd):
    return subprocess.run([sys.executable, "-m", "rig.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("folds")
    write_experiments(folder, count=4, n=12)
    return folder


@pytest.mark.parametrize("fold", [0, 1])
def test_the_held_out_fold_is_named_and_left_out_of_training(data, tmp_path, fold):
    out = tmp_path / "m.pt"
    r = rig("train", "--data", data, "--model", "resnet2d-s", "--p", "2", "--max-steps", "1",
            "--batch", "2", "--folds", "2", "--fold", fold, "--no-progress", "--out", out,
            cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    experiments = sorted(p for p in data.glob("exp-*.h5") if ".cache-" not in p.name)
    held = experiments[fold::2]
    for path in held:
        assert str(path) in r.stdout
    trained = set(load_checkpoint(out)["train_experiments"])
    assert trained == {p.stem for p in experiments if p not in held}


@pytest.mark.parametrize("flags", [["--folds", "2"], ["--fold", "0"], ["--folds", "9", "--fold", "0"],
                                   ["--folds", "2", "--fold", "2"]])  # fmt: skip
def test_fold_flags_that_do_not_make_a_split_are_a_usage_error(data, tmp_path, flags):
    r = rig("train", "--data", data, "--model", "resnet2d-s", *flags, "--out", tmp_path / "m.pt",
            cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--fold" in r.stderr and not (tmp_path / "m.pt").exists()

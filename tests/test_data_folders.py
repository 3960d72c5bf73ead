"""`rig train --data` takes what `rig session --out` writes, and every --val names one experiment.

Sessions write `DIR/<session-id>/exp-NNN.h5` and every session numbers from exp-000, so a folder
of sessions is accepted, and a bare `exp-000` over two sessions is ambiguous: refused, not taken
from every session."""

from __future__ import annotations

import pytest

from inference.data import find_experiments, split
from rig import cli


@pytest.fixture
def sessions(tmp_path):
    data = tmp_path / "data"
    for sid, n in (("S01", 2), ("S02", 3)):
        (data / sid).mkdir(parents=True)
        for i in range(n):
            (data / sid / f"exp-{i:03d}.h5").write_bytes(b"")
        (data / sid / "exp-000.cache-volume-ab12.h5").write_bytes(b"")  # never an experiment
    return data


def test_a_folder_of_sessions_and_a_session_folder_are_both_data(sessions):
    found = find_experiments([sessions])
    assert [f"{p.parent.name}/{p.name}" for p in found] == [
        "S01/exp-000.h5", "S01/exp-001.h5", "S02/exp-000.h5", "S02/exp-001.h5", "S02/exp-002.h5"
    ]  # fmt: skip
    assert len(find_experiments([sessions / "S02"])) == 3


def test_val_by_session_and_stem_holds_out_one_file_and_a_bare_stem_must_be_unique(sessions):
    paths = find_experiments([sessions])
    train, val = split(paths, ["S02/exp-000"])
    assert val == [sessions / "S02" / "exp-000.h5"] and len(train) == 4
    assert sessions / "S01" / "exp-000.h5" in train  # it was held out of every session before
    _, val = split(paths, ["exp-002"])  # only S02 has one: unambiguous
    assert val == [sessions / "S02" / "exp-002.h5"]
    with pytest.raises(
        ValueError, match=r"--val exp-000: 2 experiments .*S01/exp-000, S02/exp-000"
    ):
        split(paths, ["exp-000"])
    with pytest.raises(ValueError, match=r"--val exp-007: no such experiment among S01/exp-000"):
        split(paths, ["exp-007"])


def test_a_val_mistake_is_a_one_line_usage_error_before_anything_trains(sessions, capsys):
    args = ["train", "--data", str(sessions), "--model", "resnet2d-s", "--val", "exp-007",
            "--out", str(sessions.parent / "m.pt"), "--no-tensorboard"]  # fmt: skip
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("rig train: --val exp-007: no such experiment") and err.count("\n") == 1
    assert not (sessions.parent / "m.pt").exists()

"""`rig session` refuses, before anything connects, what it cannot run as asked (exit 2 or 3)."""

from __future__ import annotations

import pytest

from rig import cli


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "inf"], "--duration inf: must be > 0 and <= 3600 s"),
        (["--duration", "nan"], "--duration nan: must be > 0"),
        (["--duration", "0"], "--duration 0: must be > 0"),
        (["--experiments", "100000000"], "--experiments 100000000: must be between 1 and 10000"),
        (["--experiments", "0"], "--experiments 0: must be between 1"),
    ],
)
def test_an_unbounded_duration_or_experiment_count_is_a_usage_error(args, message, capsys):
    assert cli.main(["session", "--mock", *args]) == 2
    assert message in capsys.readouterr().err


def test_the_same_session_id_twice_is_refused_unless_overwrite_is_asked(tmp_path, capsys):
    folder = tmp_path / "runs" / "s1"
    folder.mkdir(parents=True)
    (folder / "exp-000.h5").write_bytes(b"an earlier run's file")
    args = ["session", "--mock", "--out", str(tmp_path / "runs"), "--session-id", "s1"]
    assert cli.main([*args, "--duration", "inf"]) == 2  # (the size check comes first)
    capsys.readouterr()
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "already holds 1 experiment file(s) (exp-000.h5)" in err and "--overwrite" in err
    assert (folder / "exp-000.h5").read_bytes() == b"an earlier run's file"
    from rig.commands.checks import check_session_folder

    assert check_session_folder(tmp_path / "runs", "s1", overwrite=True) == 0  # asked for
    assert check_session_folder(tmp_path / "runs", "s2", overwrite=False) == 0  # a new folder


def test_resume_numbers_the_new_experiments_after_the_last_file_and_refuses_nonsense(tmp_path):
    from rig.cli import UsageError
    from rig.commands.checks import check_session_folder

    folder = tmp_path / "runs" / "s1"
    folder.mkdir(parents=True)
    for name in ("exp-000.h5", "exp-001.h5", "exp-004.h5", "exp-notes.h5"):
        (folder / name).write_bytes(b"kept")
    assert check_session_folder(tmp_path / "runs", "s1", False, resume=True) == 5
    assert check_session_folder(tmp_path / "runs", "new", False, resume=True) == 0
    with pytest.raises(UsageError, match="choose one"):
        check_session_folder(tmp_path / "runs", "s1", True, resume=True)
    with pytest.raises(UsageError, match="--resume needs --session-id"):
        check_session_folder(tmp_path / "runs", None, False, resume=True)
    with pytest.raises(UsageError, match="up to 4; 9996 more would pass the 10000"):
        check_session_folder(tmp_path / "runs", "s1", False, resume=True, experiments=9996)
    assert all((folder / n).read_bytes() == b"kept" for n in ("exp-000.h5", "exp-004.h5"))


def test_a_resumed_session_draws_what_the_longer_session_would_have_drawn():
    from rig.config import load
    from rig.session import SessionOptions, make_plans

    cfg = load()
    whole = make_plans(cfg, SessionOptions(experiments=5, seed=11))
    later = make_plans(cfg, SessionOptions(experiments=2, seed=11, first_index=3))
    assert [p.index for p in later] == [3, 4]
    assert later == whole[3:]


def test_a_truth_file_where_nothing_can_be_written_is_a_bad_path(capsys):
    assert cli.main(["session", "--mock", "--truth", "/proc/x.h5"]) == 3
    assert "/proc" in capsys.readouterr().err


def test_an_estimate_checkpoint_that_is_no_checkpoint_is_refused_before_anything_starts(
    tmp_path, capsys
):
    import zipfile

    png = tmp_path / "some.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    other_zip = tmp_path / "notes.pt"
    with zipfile.ZipFile(other_zip, "w") as z:
        z.writestr("notes.txt", "not a model")
    for path, problem in ((png, "not a readable zip archive"), (other_zip, "without data.pkl")):
        args = ["session", "--mock", "--estimate", str(path), "--out", str(tmp_path / "runs")]
        assert cli.main(args) == 3  # it aborted the session with exit 1 before
        err = capsys.readouterr().err
        assert err.startswith(f"rig session: checkpoint {path}: ") and problem in err, err
        assert err.count("\n") == 1
    assert not (tmp_path / "runs").exists()


def test_piped_to_a_log_the_session_prints_whole_lines_and_whole_statuses(tmp_path):
    """Off a terminal the progress bar was redrawn in place and the summary cut to 80 columns
    (`exp 000 ━━━ 0:0…`, status `comple…`): a CI log gets whole lines instead."""
    import subprocess
    import sys

    import tomli_w

    from tests._session_helpers import FAST, LIGHT_OCT, NO_LIMIT, PATIENT, merged

    cfg = tmp_path / "rig.toml"
    cfg.write_text(tomli_w.dumps(merged(FAST, NO_LIMIT, PATIENT, LIGHT_OCT)))
    cmd = [sys.executable, "-m", "rig.cli", "session", "--mock", "--config", str(cfg),
           "--experiments", "1", "--duration", "3", "--out", str(tmp_path / "runs"),
           "--session-id", "s", "--seed", "5"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)  # stdout: a pipe
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert "…" not in r.stdout and "\r" not in r.stdout
    progress = [line for line in lines if line.startswith("exp 000 ")]
    assert progress and all("vol/s" in line and "limit 8" in line for line in progress)
    assert any("exp-000.h5" in line and "complete" in line for line in lines), r.stdout[-2000:]

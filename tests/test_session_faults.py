"""Session faults on the mock rig: a lost hexapod or OCT, kill -9, Ctrl-C, a refused config,
a disk that fills up mid-experiment (a real small file system), a session id that is a path."""

from __future__ import annotations

import os
import re
import resource
import signal
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pytest

from mocks.truth import open_truth
from recorder import open_experiment
from rig.cli import main as rig
from rig.commands.session import run_session as run_session_cli
from rig.session import SessionOptions
from tests._recorder_helpers import small_filesystem
from tests._session_helpers import (
    FAST,
    LIGHT_OCT,
    NO_LIMIT,
    PATIENT,
    PATIENT_WRENCH,
    merged,
    run_session,
    when,
    write_config,
    written,
)

# the mock rig's and the sessions' OCT at LIGHT_OCT (see there) unless a test says otherwise
pytestmark = pytest.mark.mock_rig(overrides=LIGHT_OCT)


def test_hexapod_disconnect_mid_experiment_aborts_cleanly(child_rig, tmp_path):
    s = run_session(
        child_rig, tmp_path / "d", duration_s=6.0, overrides=merged(FAST, NO_LIMIT, PATIENT),
        on_start=lambda sess, plan: when(
            lambda: written(sess) >= 60, child_rig.hexapod.drop_clients
        ),
    )  # fmt: skip
    r = s.results[0]
    assert r.status.startswith("aborted: hexapod connection lost"), r.status
    assert s.failure and "hexapod" in s.failure
    with open_experiment(r.path) as e:
        assert e.status == r.status
        assert e.n_volumes >= 60  # what was recorded before the loss is kept
        assert any(k == "stop" and "hexapod error" in d for _, k, d in e.events)
    assert not any(t.name == "executor" and t.is_alive() for t in threading.enumerate())


def test_a_lost_oct_mid_experiment_halts_motion_and_aborts_naming_it(child_rig, tmp_path):
    s = run_session(
        child_rig, tmp_path / "o", duration_s=6.0,
        overrides=merged(FAST, NO_LIMIT, PATIENT_WRENCH),  # the volume watchdog at its default
        on_start=lambda sess, plan: when(lambda: written(sess) >= 60, child_rig.oct.close),
    )  # fmt: skip
    r = s.results[0]
    assert r.status.startswith("aborted: OCT lost (no volume for"), r.status
    assert s.failure == r.status.removeprefix("aborted: ")
    assert r.trip.cause == "stale volume stream"
    with open_experiment(r.path) as e:
        assert e.status == r.status and 60 <= e.n_volumes < 100
        assert e.n_wrench > 5 * e.n_volumes  # the force stream went on being recorded


def test_malformed_config_is_refused_before_any_motion(mock_rig, tmp_path):
    cfg = write_config(
        tmp_path / "rig.toml", mock_rig.endpoints, LIGHT_OCT, {"session": {"depth_max_mm": -1.0}}
    )
    code = run_session_cli(SessionOptions(config_path=cfg, out=tmp_path / "out", quiet=True))
    assert code == 2
    time.sleep(0.2)
    assert mock_rig.hexapod is not None and mock_rig.hexapod.command_log == []
    assert not (tmp_path / "out").exists()


def test_kill_9_mid_experiment_leaves_a_readable_file_up_to_1_s_before(child_rig, tmp_path):
    cfg = write_config(tmp_path / "rig.toml", child_rig.endpoints, NO_LIMIT, PATIENT, LIGHT_OCT)
    out = tmp_path / "runs"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "rig.cli", "session", "--config", str(cfg), "--duration", "30",
           "--out", str(out), "--session-id", "k", "--quiet", "--seed", "3"]  # fmt: skip
    log = tmp_path / "session.log"
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    path = out / "k" / "exp-000.h5"
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:  # until about 3 s of volumes are on disk
            if path.exists():
                try:
                    with open_experiment(path) as e:
                        if e.n_volumes > 180:
                            break
                except (OSError, ValueError, KeyError):
                    pass
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)
        else:
            pytest.fail("the session wrote no volumes in time")
        time.sleep(0.37)
        proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic_ns()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    child_rig.truth.flush()
    truth = open_truth(child_rig.truth_path)
    with open_experiment(path) as e:
        assert e.status == "recording"  # killed: never closed
        fi = e["oct/frame_index"]
        assert len(fi) > 0 and np.all(np.diff(fi) == 1)
        sent = truth["oct/frame_index"][
            (truth["oct/t_send_ns"] <= t_kill - 1_000_000_000) & (truth["oct/frame_index"] >= fi[0])
        ]
        missing = np.setdiff1d(sent, fi)
        assert missing.size == 0, f"{missing.size} volumes sent > 1 s before the kill are missing"
        assert e.n_wrench > 0 and e.n_labels >= e.n_volumes - 1  # a label may trail its volume


def test_ctrl_c_stops_the_hexapod_closes_the_file_and_exits_non_zero(child_rig, tmp_path):
    cfg = write_config(tmp_path / "rig.toml", child_rig.endpoints, NO_LIMIT, LIGHT_OCT)
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "rig.cli", "session", "--config", str(cfg), "--duration", "20",
           "--experiments", "2", "--out", str(out), "--session-id", "c", "--seed", "4"]  # fmt: skip
    log = tmp_path / "session.log"
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
    path = out / "c" / "exp-000.h5"
    try:
        deadline = time.monotonic() + 40
        while not path.exists():  # the experiment has started recording
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        time.sleep(1.5)
        t_int = time.monotonic_ns()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert code == 130, text
    assert "interrupted by the operator" in text and "not run" in text
    with open_experiment(path) as e:
        assert e.status == "stopped: operator"
        assert any(k == "stop" and "Ctrl-C" in d for _, k, d in e.events)
    child_rig.truth.flush()
    truth = open_truth(child_rig.truth_path)
    cmds, t = truth["hexapod/command"], truth["hexapod/t_recv_ns"]
    assert np.any((cmds == "#24") & (t > t_int))
    assert not (out / "c" / "exp-001.h5").exists()


SMALL_OCT = {"oct": {"shape": [16, 16, 64]}}  # 32 kB volumes: 2 MB/s, a 6 s experiment fits 32 MB


def _session_cmd(cfg, out, sid: str, duration: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli", "session", "--config", str(cfg), "--duration",
            duration, "--out", str(out), "--session-id", sid, "--quiet", "--seed", "3"]  # fmt: skip


@pytest.mark.mock_rig(overrides=SMALL_OCT)
def test_a_disk_filling_up_mid_experiment_stops_motion_and_closes_the_file_saying_so(
    mock_rig, tmp_path
):
    """The issue: on a 60 MB disk #24 was sent, then the session segfaulted (rc -11), leaving
    the file at `recording`. Here another writer fills a 32 MB tmpfs while the session records
    (without a mount: RLIMIT_FSIZE makes the session's own writes fail, EFBIG)."""
    # PATIENT: the subject is the write error's stop. At the default watchdogs (100 ms without
    # a wrench) a loaded host trips a stale-wrench stop first (104-120 ms, 3 runs of 3 beside a
    # busy suite); the file's close then meets the full disk, and its error event (stamped when
    # that write failed) comes after both #24s (0.53 s in CI, 1.13 s here): nothing to stop
    cfg = write_config(tmp_path / "rig.toml", mock_rig.endpoints, NO_LIMIT, PATIENT, SMALL_OCT)
    disk = tmp_path / "disk"
    log = tmp_path / "session.log"
    with small_filesystem(disk, 32) as mounted:
        limit = None if mounted else (lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (4 << 20, resource.RLIM_INFINITY)))  # fmt: skip
        with open(log, "w") as f:
            proc = subprocess.Popen(_session_cmd(cfg, disk, "f", "6"), stdout=f,
                                    stderr=subprocess.STDOUT, preexec_fn=limit)  # fmt: skip
        path = disk / "f" / "exp-000.h5"
        try:
            deadline = time.monotonic() + 40
            while True:  # until about half a second of volumes is on disk
                assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
                if path.exists():
                    try:
                        with open_experiment(path) as e:
                            if e.n_volumes > 30:
                                seen = e["oct/frame_index"].tolist()
                                last_seen = e.volume(len(seen) - 1)
                                break
                    except (OSError, ValueError):
                        pass
                time.sleep(0.05)
            if mounted:  # another writer takes the rest of the disk
                with open(disk / "filler", "wb") as filler:
                    with pytest.raises(OSError):
                        while True:
                            filler.write(b"\0" * (1 << 20))
                            filler.flush()
            code = proc.wait(60)
        finally:
            if proc.poll() is None:
                proc.kill()
        text = log.read_text()
        reason = "No space left on device" if mounted else "File too large"
        status = f"aborted: write error: {reason}"
        assert code == 1, text  # non-zero, and no signal (the issue: -11)
        assert f"session aborted: write error on {path}: motion stopped; " in text
        # the stop the session reports is the write error's (not an earlier trip of another
        # cause, after which the disk's failure has no motion left to stop)
        stops_said = re.findall(r"^STOP: (.*)$", text, re.MULTILINE)
        assert stops_said and stops_said[0].startswith("write error: "), text
        if mounted:
            assert f"file closed with status {status!r}, keeping " in text
            with h5py.File(path, "r") as f:  # closed: plain h5py opens it
                assert f.attrs["status"] == status
        mock_rig.truth.flush()
        truth = open_truth(mock_rig.truth_path)
        sent_all = truth["oct/frame_index"]
        with open_experiment(path) as e:
            assert e.status == status
            fi = e["oct/frame_index"]
            # no hole in what the file keeps: exactly the frames the OCT mock sent from its first
            # volume to its last (on a loaded host the mock's sender, 0.5 s behind, skips frames
            # itself: gaps of 1-10 frames it never sent, none of them lost by the stack)
            assert np.array_equal(fi, sent_all[(sent_all >= fi[0]) & (sent_all <= fi[-1])])
            assert fi[: len(seen)].tolist() == seen
            assert np.array_equal(e.volume(len(seen) - 1), last_seen)
            t_err, kind, detail = e.events[-1]
            assert kind == "error" and reason in detail
            assert e.n_wrench > 5 * len(seen) and e.n_labels >= e.n_volumes - 1  # may trail one
        cmds, t = truth["hexapod/command"], truth["hexapod/t_recv_ns"]
        stops = t[cmds == "#24"]
        print(f"#24 at {[round((int(x) - int(t_err)) / 1e6, 1) for x in stops]} ms from the error")
        assert np.any((stops >= t_err) & (stops < t_err + 1_000_000_000)), "no #24 after the error"
        # every volume the OCT sent more than a flush (0.5 s, + transport) before the error is kept
        sent = truth["oct/frame_index"][
            (truth["oct/t_send_ns"] <= t_err - 1_000_000_000) & (truth["oct/frame_index"] >= fi[0])
        ]
        assert np.setdiff1d(sent, fi).size == 0


def test_an_experiment_that_cannot_fit_is_refused_naming_folder_free_and_needed_bytes(
    mock_rig, tmp_path
):
    cfg = write_config(tmp_path / "rig.toml", mock_rig.endpoints, NO_LIMIT, LIGHT_OCT)
    disk = tmp_path / "disk"
    with small_filesystem(disk, 60) as mounted:
        # the 60 MB disk and a 10 s experiment (about 0.6 GB); without a mount, an
        # experiment longer than any disk here holds
        duration = "10" if mounted else "10000000"
        r = subprocess.run(_session_cmd(cfg, disk, "s", duration), capture_output=True,
                           text=True, timeout=120)  # fmt: skip
        folder = disk / "s"
        m = re.search(
            rf"not enough free space in {re.escape(str(folder))}: (\d+) bytes free \(\S+ MB\), "
            r"experiment 0 \(\S+ s\) needs about (\d+) bytes",
            r.stdout,
        )
        assert r.returncode == 1 and m, r.stdout + r.stderr
        free, need = map(int, m.groups())
        assert free < need and (not mounted or free <= 60 << 20)
        assert not list(folder.glob("*.h5"))
    time.sleep(0.2)
    assert mock_rig.hexapod.command_log == []  # refused before anything connected


@pytest.mark.parametrize("sid", ["../../x", "ABSOLUTE", "..", ".", "a/b", "x" * 65, "", "a b"])
def test_a_session_id_that_is_not_a_plain_name_is_refused_before_anything_connects(
    mock_rig, tmp_path, capsys, sid
):
    if sid == "ABSOLUTE":
        sid = str(tmp_path / "elsewhere")
    cfg = write_config(tmp_path / "rig.toml", mock_rig.endpoints, NO_LIMIT, LIGHT_OCT)
    out = tmp_path / "a" / "b" / "runs"
    code = run_session_cli(SessionOptions(config_path=cfg, out=out, session_id=sid, quiet=True))
    assert code == 2
    assert f"refused before any motion: --session-id {sid!r}: must be a plain folder name" in (
        capsys.readouterr().out
    )
    code = rig(["session", "--config", str(cfg), "--out", str(out), "--session-id", sid])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(f"rig session: --session-id {sid!r}: must be"), err
    time.sleep(0.2)
    assert mock_rig.hexapod.command_log == []
    assert not (tmp_path / "a").exists() and not (tmp_path / "elsewhere").exists()  # no folder


@pytest.mark.mock_rig(overrides={**LIGHT_OCT, "mock": {"reference_time_s": 1.5}})
def test_a_stop_while_the_hexapod_references_stops_the_first_experiment_and_names_the_stop(
    child_rig, tmp_path
):
    """The #24 of a stop halts the referencing, which then ends with unreferenced axes: the
    session reports the stop that caused it, not a referencing error."""
    hexapod = child_rig.hexapod
    when(
        lambda: any(text.split()[0] == "FRF" for _, text in hexapod.command_log),
        lambda: child_rig.netft.set_faults(stall_ms=400),
    )
    s = run_session(
        child_rig, tmp_path / "r", duration_s=2.0, experiments=2, overrides=merged(FAST, NO_LIMIT)
    )
    assert [r.status for r in s.results] == ["stopped: stale wrench stream", "not run"]
    assert s.failure is None and s.results[0].path is None  # nothing was recorded
    assert "no wrench for" in s.results[0].trip.detail
    commands = [text for _, text in hexapod.command_log]
    frf = commands.index(next(c for c in commands if c.split()[0] == "FRF"))
    assert "#24" in commands[frf:] and not any(c.startswith("MOV") for c in commands[frf:])


@pytest.mark.mock_rig(overrides={**LIGHT_OCT, "mock": {"reference_time_s": 1.5}})
def test_once_a_stop_while_referencing_is_cleared_the_hexapod_references_again_and_the_next_runs(
    child_rig, tmp_path
):
    """Nothing moves an unreferenced hexapod: the clear retracts nothing (the stop came before
    any motion of the session), and the next experiment starts from a new referencing."""
    hexapod = child_rig.hexapod
    when(
        lambda: any(text.split()[0] == "FRF" for _, text in hexapod.command_log),
        lambda: child_rig.netft.set_faults(stall_ms=400),
    )
    s = run_session(
        child_rig, tmp_path / "r", duration_s=2.0, experiments=2,
        overrides=merged(FAST, NO_LIMIT), clear_stops_as="test operator",
    )  # fmt: skip
    assert [r.status for r in s.results] == ["stopped: stale wrench stream", "complete"]
    assert s.failure is None
    commands = [text for _, text in hexapod.command_log]
    frf = [i for i, c in enumerate(commands) if c.split()[0] == "FRF"]  # not FRF? queries
    assert len(frf) == 2  # referenced again once the stop was cleared
    assert not any(c.startswith("MOV") for c in commands[frf[0] : frf[1]])

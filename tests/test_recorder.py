"""The recorder: schema 1 exactly, labels, SWMR reading, crash safety, draining, input checks,
a full disk (a real small file system), and `rig recover` on what kill -9 leaves."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from _recorder_helpers import SHAPE, make_writer, record, small_filesystem, vol, wr

from recorder import h5file, open_experiment
from recorder.recorder import Recorder
from recorder.sync import Labeler, label_volumes
from recorder.writer import STREAMS, WriterError, reserve_path, sidecar_path
from rig.cli import main as rig

ROOT = Path(__file__).resolve().parent.parent

MS = 1_000_000
P = 2 * MS  # wrench period, 500 Hz

SCHEMA = {
    "oct/volume": ("uint16", (0, 32, 32, 430)),
    "oct/t_ns": ("int64", (0,)),
    "oct/t_recv_ns": ("int64", (0,)),
    "oct/frame_index": ("int64", (0,)),
    "force/counts": ("int32", (0, 6)),
    "force/status": ("uint32", (0,)),
    "force/rdt_sequence": ("uint32", (0,)),
    "force/ft_sequence": ("uint32", (0,)),
    "force/t_ns": ("int64", (0,)),
    "force/t_recv_ns": ("int64", (0,)),
    "force/wrench": ("float64", (0, 6)),
    "force/tip": ("float64", (0, 3)),
    "force/tip_magnitude": ("float64", (0,)),  # schema 1.1
    "force/time_s": ("float64", (0,)),  # schema 1.1
    "hexapod/pose": ("float64", (0, 6)),
    "hexapod/t_ns": ("int64", (0,)),
    "hexapod/target": ("float64", (0, 6)),
    "label/force": ("float32", (0,)),
    "label/force_vector": ("float32", (0, 3)),
    "label/valid": ("bool", (0,)),
    "estimate/seq": ("int64", (0,)),
    "estimate/t_ns": ("int64", (0,)),
    "estimate/frame_index": ("int64", (0,)),
    "estimate/horizon": ("int32", (0,)),
    "estimate/force": ("float32", (0,)),
    "estimate/latency_ns": ("int64", (0,)),
    "estimate/t_recv_ns": ("int64", (0,)),
}
ROOT_ATTRS = {
    "schema", "created_utc", "session_id", "experiment_index", "software_version",
    "rig_config", "trajectory", "status", "counters", "estimator",
}  # fmt: skip


@pytest.fixture
def path(tmp_path):
    return tmp_path / "exp-000.h5"


@pytest.mark.parametrize("compression", ["none", "lzf", "gzip"])
def test_a_new_file_holds_every_schema_1_dataset_before_any_append(path, compression):
    w = make_writer(path, volume_shape=(32, 32, 430), compression=compression)
    try:
        with h5py.File(path, "r", libver="latest", swmr=True) as f:
            found = {"events": f["events"]}
            for group in ("oct", "force", "hexapod", "label", "estimate"):  # /entry links to them
                f[group].visititems(
                    lambda n, o, g=group: found.update({f"{g}/{n}": o})
                    if isinstance(o, h5py.Dataset) else None
                )  # fmt: skip
            assert sorted(found) == sorted([*SCHEMA, "events"])
            assert [k for k in f if k not in ("entry", "events")] == sorted(
                {name.split("/")[0] for name in SCHEMA}
            )
            for name, (dtype, shape) in SCHEMA.items():
                assert (str(found[name].dtype), found[name].shape) == (dtype, shape), name
                assert found[name].maxshape[0] is None, name
                assert "units" in found[name].attrs, name
            ev = found["events"].dtype
            assert ev.names == ("t_ns", "kind", "detail") and ev["t_ns"] == np.int64
            vol_ds = found["oct/volume"]
            assert vol_ds.chunks == (1, 32, 32, 430)
            assert vol_ds.compression == (None if compression == "none" else compression)
            assert found["force/tip"].attrs["units"] == "N"
            assert found["hexapod/t_ns"].attrs["units"] == "ns"
            assert found["estimate/force"].attrs["units"] == "N"
            assert found["estimate/latency_ns"].attrs["units"] == "ns"
            assert ROOT_ATTRS <= set(f.attrs)
            assert int(f.attrs["schema"]) == 1
            assert f.attrs["status"] == "recording"
    finally:
        w.close("complete")


def test_labels_interpolate_linearly_between_bracketing_samples():
    wt = np.arange(0, 100 * P, P, dtype=np.int64)
    tip = np.stack([1e-9 * wt, -2e-9 * wt, np.full(len(wt), 0.5)], axis=1)
    vt = np.array([0, 3 * MS, 7_777_777, 99 * P], np.int64)
    mag, vec, valid = label_volumes(vt, wt, tip, P)
    assert valid.all()
    expect = np.stack([1e-9 * vt, -2e-9 * vt, np.full(4, 0.5)], axis=1)
    assert np.allclose(vec, expect, atol=1e-6)
    assert np.allclose(mag, np.linalg.norm(expect, axis=1), atol=1e-6)
    assert mag.dtype == np.float32 and vec.dtype == np.float32


def test_labels_across_a_gap_wider_than_two_periods_are_invalid_never_invented():
    wt = np.array([0, P, 2 * P, 4 * P, 7 * P + 1, 8 * P], np.int64)  # 2P gap ok, >2P not
    tip = np.ones((len(wt), 3))
    vt = np.array([-1, P // 2, 3 * P, 5 * P, 7 * P + 1, 8 * P, 8 * P + 1], np.int64)
    mag, vec, valid = label_volumes(vt, wt, tip, P)
    assert valid.tolist() == [False, True, True, False, True, True, False]
    assert np.isnan(mag[~valid]).all() and np.isnan(vec[~valid]).all()
    assert np.allclose(mag[valid], np.sqrt(3))


def test_labels_sort_reordered_wrench_samples_first():
    wt = np.array([0, 2 * P, P, 3 * P], np.int64)
    tip = np.array([[0, 0, 0], [0, 0, 2], [0, 0, 1], [0, 0, 3]], float)
    mag, _, valid = label_volumes(np.array([P + P // 2]), wt, tip, P)
    assert valid[0] and mag[0] == pytest.approx(1.5)


def test_online_labeler_waits_for_the_wrench_stream_then_matches_the_batch_labels():
    lab = Labeler(P, latency_ns=10 * MS)
    lab.add_volume(5 * MS, "a")
    lab.add_volume(9 * MS, "b")
    for k in range(3):  # samples at 0, 2, 4 ms: nothing has passed 5 ms yet
        lab.add_wrench(k * P, (0, 0, k))
    assert lab.ready(now_ns=6 * MS) == []
    lab.add_wrench(3 * P, (0, 0, 3))
    out = lab.ready(now_ns=7 * MS)
    assert [o[0] for o in out] == ["a"] and out[0][3] is True
    assert out[0][1] == pytest.approx(2.5)
    # "b" never gets a sample after it: decided invalid once 2 periods + latency have passed
    assert lab.ready(now_ns=9 * MS + 2 * P + 10 * MS) == []
    out = lab.ready(now_ns=9 * MS + 2 * P + 10 * MS + 1)
    assert [o[0] for o in out] == ["b"] and out[0][3] is False and np.isnan(out[0][1])


def test_recorder_writes_every_stream_with_labels_in_step_with_volumes(path):
    rec = Recorder(make_writer(path), wrench_period_ns=P).start()
    t0 = 10**12
    for k in range(500):
        rec.put_wrench(wr(k, t0 + k * P), tip=(0.0, 0.0, 0.001 * k), wrench=(1, 2, 3, 4, 5, 6))
    for i in range(60):
        rec.put_volume(vol(i, t0 + i * 16_666_667 + MS))
    for j in range(25):
        rec.put_pose(t0 + j * 40 * MS, [0, 0, -j, 0, 0, 0], [0, 0, -j - 1, 0, 0, 0])
    rec.put_event(t0, "operator", "started")
    counters = rec.close("stopped: force limit")
    with open_experiment(path) as e:
        assert (e.n_volumes, e.n_labels, e.n_wrench, e.n_poses) == (60, 60, 500, 25)
        assert e.status == "stopped: force limit"
        assert e["oct/frame_index"].tolist() == list(range(60))
        assert e.volume(7)[0, 0, 0] == 7 and e.volume(7).shape == SHAPE
        vt = e["oct/t_ns"]
        assert np.allclose(e["label/force"], 0.001 * (vt - t0) / P, atol=1e-6)
        assert e["label/valid"].all()
        assert np.allclose(e["force/wrench"][0], [1, 2, 3, 4, 5, 6])
        assert e["force/counts"][3].tolist() == [3, -3, 6, 0, 0, 0]
        assert e["hexapod/target"][2].tolist() == [0, 0, -3, 0, 0, 0]
        assert e.events == [(t0, "operator", "started")]
        assert e.counters == counters
        assert counters["volume"]["written"] == 60 and counters["labels"]["valid"] == 60
        assert e.trajectory == {"kind": "sine", "amplitude_mm": 1.5}
        assert e.config_text.startswith("[tool]")
        assert (e.session_id, e.experiment_index, e.software_version) == ("s1", 3, "0.1.0")


def test_close_drains_everything_already_received(path):
    rec = Recorder(make_writer(path), wrench_period_ns=P, queue_size=100_000).start()
    for k in range(5000):
        rec.put_wrench(wr(k, k * P), tip=(0, 0, 0))
    for i in range(200):
        rec.put_volume(vol(i, i * 16 * MS))
    counters = rec.close("complete")  # at once: most of it is still queued
    assert counters["wrench"]["received"] == 5000 and counters["wrench"]["dropped"] == 0
    with open_experiment(path) as e:
        assert (e.n_wrench, e.n_volumes, e.n_labels) == (5000, 200, 200)
        assert e.status == "complete"
    assert rec.put_volume(vol(201, 0)) is False  # after close: refused and counted
    assert rec.counters["volume"]["dropped"] == 1


def test_a_full_queue_drops_without_blocking_and_counts_the_drops(path):
    rec = Recorder(make_writer(path), queue_size=16)  # writer thread not started: nothing drains
    t = time.monotonic()
    accepted = [rec.put_wrench(wr(k, k * P), tip=(0, 0, 0)) for k in range(20)]
    assert time.monotonic() - t < 5  # generous: the point is that put never waits for space
    assert accepted == [True] * 16 + [False] * 4
    assert (rec.counters["wrench"]["received"], rec.counters["wrench"]["dropped"]) == (16, 4)
    rec.close("complete")
    with open_experiment(path) as e:
        assert e.n_wrench == 16
        assert e.counters["wrench"]["dropped"] == 4


def test_sequence_gaps_are_counted_and_recorded_as_events(path):
    rec = Recorder(make_writer(path), wrench_period_ns=P).start()
    for k in [0, 1, 2, 6, 7, 0xFFFFFFFF]:
        rec.put_wrench(wr(k, k * P), tip=(0, 0, 0))
    for i in [0, 1, 3]:
        rec.put_volume(vol(i, i * 16 * MS))
    counters = rec.close("complete")
    assert counters["wrench"]["gaps"] == 3 + (0xFFFFFFFF - 8)
    assert counters["volume"]["gaps"] == 1
    with open_experiment(path) as e:
        gaps = [d for _, k, d in e.events if k == "gap"]
        assert "wrench: 3 missing after 2" in gaps and "volume: 1 missing after 1" in gaps


def _estimate(seq: int, frame: int, force: float) -> dict:
    return {"seq": seq, "t_ns": frame * 16 * MS, "frame_index": frame, "horizon": 2,
            "force": force, "latency_ns": 3 * MS, "model": "m", "skipped": 0}  # fmt: skip


def test_estimates_are_recorded_with_their_arrival_and_seq_gaps_counted(path):
    w = make_writer(path, estimator_json={"model": "m", "horizon": 2})
    rec = Recorder(w, wrench_period_ns=P).start()
    for seq, frame, force in [(0, 10, 0.1), (1, 11, 0.2), (4, 14, 0.5)]:
        rec.put_estimate(_estimate(seq, frame, force), t_recv_ns=frame * 16 * MS + 4 * MS)
    bad = _estimate(5, 15, 0.6)
    del bad["force"]
    rec.put_estimate(bad, 0)
    counters = rec.close("complete")
    assert counters["estimate"] == {"received": 4, "dropped": 0, "written": 3, "rejected": 1,
                                    "gaps": 2, "gap_events": 1}  # fmt: skip
    with open_experiment(path) as e:
        assert e.n_estimates == 3 and e.estimator == {"model": "m", "horizon": 2}
        assert e["estimate/seq"].tolist() == [0, 1, 4]
        assert e["estimate/frame_index"].tolist() == [10, 11, 14]
        assert e["estimate/force"].tolist() == pytest.approx([0.1, 0.2, 0.5])
        assert e["estimate/t_recv_ns"].tolist() == [(f * 16 + 4) * MS for f in (10, 11, 14)]
        assert set(e["estimate/horizon"].tolist()) == {2}
        assert set(e["estimate/latency_ns"].tolist()) == {3 * MS}
        assert "estimate: 2 missing after 1" in [d for _, k, d in e.events if k == "gap"]
        assert any(k == "error" and "estimate refused" in d for _, k, d in e.events)


def test_a_file_without_estimate_datasets_reads_them_as_empty(path):
    make_writer(path).close("complete")
    with h5py.File(path, "a") as f:  # as written before /estimate existed
        del f["estimate"]
        del f.attrs["estimator"]
    with open_experiment(path) as e:
        assert e.n_estimates == 0 and e.estimator == {}
        assert e["estimate/force"].shape == (0,) and e["estimate/force"].dtype == np.float32


def test_bad_input_names_the_field_and_leaves_the_file_consistent(path):
    w = make_writer(path)
    w.append_volume(0, 1, 2, np.zeros(SHAPE, np.uint16))
    with pytest.raises(WriterError, match=r"oct/volume: shape \(8, 8, 63\), expected \(8, 8, 64\)"):
        w.append_volume(1, 1, 2, np.zeros((8, 8, 63), np.uint16))
    with pytest.raises(WriterError, match="oct/volume: dtype float32, expected uint16"):
        w.append_volume(1, 1, 2, np.zeros(SHAPE, np.float32))
    with pytest.raises(WriterError, match=r"force/counts: shape \(5,\), expected \(6,\)"):
        w.append_wrench(1, 2, 3, 4, 0, [1, 2, 3, 4, 5], [0.0] * 6, [0.0] * 3)
    with pytest.raises(WriterError, match="force/counts: dtype float64, expected an integer"):
        w.append_wrench(1, 2, 3, 4, 0, [1.5] * 6, [0.0] * 6, [0.0] * 3)
    with pytest.raises(WriterError, match=r"hexapod/pose: shape \(5,\)"):
        w.append_pose(1, [0] * 5, [0] * 6)
    with pytest.raises(WriterError, match=r"force/tip: shape \(4, 3\), expected \(3, 3\)"):
        w.append_wrenches([1, 2, 3], [1, 2, 3], [1, 2, 3], [1, 2, 3], [0] * 3,
                          np.zeros((3, 6), int), np.zeros((3, 6)), np.zeros((4, 3)))  # fmt: skip
    w.append_wrench(1, 2, 3, 4, 0, [1, 2, 3, 4, 5, 6], [0.0] * 6, [0.0] * 3)
    with pytest.raises(WriterError, match="status = 'done'"):
        w.close("done")
    w.close("complete")
    with open_experiment(path) as e:
        assert (e.n_volumes, e.n_wrench, e.n_poses) == (1, 1, 0)
        with h5py.File(path, "r") as f:  # no column got a row the others did not
            assert {f[n].shape[0] for n in SCHEMA if n.startswith("force/")} == {1}


@pytest.mark.parametrize(
    "bad, message",
    [
        (vol(1, 20 * MS, shape=(8, 8, 32)), "oct/volume: shape (8, 8, 32)"),
        # a u64 frame_index over int64 (a valid OCT header) was stored wrapped, as -2**63
        (vol(2**64 - 1, 20 * MS), "oct/frame_index = 18446744073709551615"),
    ],
    ids=["shape", "frame-index-over-int64"],
)
def test_recorder_rejects_a_malformed_volume_with_an_error_event_and_keeps_recording(
    path, bad, message
):
    rec = Recorder(make_writer(path), wrench_period_ns=P).start()
    for k in range(50):
        rec.put_wrench(wr(k, k * P), tip=(0, 0, 0))
    rec.put_volume(vol(0, 10 * MS))
    rec.put_volume(bad)
    rec.put_volume(vol(2, 30 * MS))
    counters = rec.close("complete")
    assert counters["volume"]["rejected"] == 1 and counters["volume"]["written"] == 2
    with open_experiment(path) as e:
        assert e["oct/frame_index"].tolist() == [0, 2]
        errors = [d for _, k, d in e.events if k == "error"]
        assert len(errors) == 1 and message in errors[0]


def test_an_integer_over_int64_is_refused_naming_field_value_and_limit(path):
    """A u64 frame_index from the OCT stream (2**64 - 1 is a valid header) was stored wrapped,
    as -2**63, with only a numpy warning."""
    w = make_writer(path)
    with pytest.raises(WriterError, match=r"oct/frame_index = 18446744073709551615: over the "
                                          r"file's int64 maximum 9223372036854775807"):  # fmt: skip
        w.append_volume(2**64 - 1, 1, 2, np.zeros(SHAPE, np.uint16))
    with pytest.raises(WriterError, match="force/rdt_sequence"):
        w.append_wrench(1, 2, 2**63, 4, 0, [1, 2, 3, 4, 5, 6], [0.0] * 6, [0.0] * 3)
    w.close("complete")


@pytest.fixture
def writer_process(path):
    helper = Path(__file__).with_name("_recorder_helpers.py")
    proc = subprocess.Popen(
        [sys.executable, str(helper), str(path)], stdout=subprocess.PIPE, text=True
    )
    yield proc
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)
    proc.stdout.close()


def _read_puts(proc, until_frame: int) -> list[tuple[int, int]]:
    puts = []
    for line in proc.stdout:
        _, i, t = line.split()
        puts.append((int(i), int(t)))
        if int(i) >= until_frame:
            return puts
    raise AssertionError(f"writer process ended early (rc {proc.poll()})")


def test_reader_sees_a_file_grow_while_another_process_writes_it(path, writer_process):
    _read_puts(writer_process, 40)
    with open_experiment(path) as e:
        first = e.n_volumes
        assert e.status == "recording"
        _read_puts(writer_process, 100)
        e.refresh()
        assert e.n_volumes > first > 0
        assert e.n_labels == e.n_volumes or e.n_labels == e.n_volumes - 1
        assert e.n_wrench > 8 * e.n_volumes


def test_blosc_compressed_volumes_read_back_exactly(path):
    pytest.importorskip("hdf5plugin")
    w = make_writer(path, compression="blosc-zstd")
    data = np.random.default_rng(1).integers(0, 4000, SHAPE, dtype=np.uint16)
    w.append_volume(0, 1, 2, data)
    w.close("complete")
    with open_experiment(path) as e:
        assert np.array_equal(e.volume(0), data)


def test_unknown_compression_is_refused_by_name(path):
    with pytest.raises(WriterError, match="compression = 'zip'"):
        make_writer(path, compression="zip")


def test_sigkill_leaves_a_readable_file_with_everything_up_to_one_second_before(
    path, writer_process
):
    puts = _read_puts(writer_process, 150)  # 2.5 s of recording
    os.kill(writer_process.pid, signal.SIGKILL)
    t_kill = time.monotonic_ns()
    writer_process.wait(10)
    with open_experiment(path) as e:
        frames = e["oct/frame_index"].tolist()
        assert frames == list(range(len(frames)))
        due = [i for i, t in puts if t <= t_kill - 1_000_000_000]
        assert len(due) >= 60
        assert set(due) <= set(frames)
        assert e.status == "recording"  # never closed
        assert e.n_wrench >= 500
        assert np.allclose(e.volume(len(frames) - 1), len(frames) - 1)
        assert e["label/valid"][: len(due)].all()
        json.dumps(e.counters)


def _rig(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """The CLI in a child process, as an operator runs it."""
    return subprocess.run([sys.executable, "-m", "rig.cli", *argv], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)  # fmt: skip


def test_kill_9_leaves_a_file_plain_h5py_refuses_until_rig_recover_clears_it(path, writer_process):
    puts = _read_puts(writer_process, 120)
    os.kill(writer_process.pid, signal.SIGKILL)
    t_kill = time.monotonic_ns()
    writer_process.wait(10)
    with pytest.raises(OSError, match="already open for write"):  # the issue: README said it reads
        h5py.File(path, "r")
    with open_experiment(path) as e:  # our reader reads it as it stands, and says how it was left
        assert (e.mode, e.status) == ("writer gone", "recording")
        n, nw, frames = e.n_volumes, e.n_wrench, e["oct/frame_index"].tolist()
        t_last = (int(e["oct/t_ns"][-1]) - int(e["oct/t_ns"][0])) / 1e9
    shown = _rig("inspect", str(path))
    assert shown.returncode == 0 and "status: recording" in shown.stdout
    assert "left open for writing by a writer that is gone" in shown.stdout
    assert f"rig recover {path}" in shown.stdout

    before = hashlib.sha256(path.read_bytes()).hexdigest()
    done = _rig("recover", str(path))
    status = f"interrupted: last intact volume {n - 1} at t={t_last:.3f} s"
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(
        f"{path}: recovered: open-for-write flag cleared, status {status!r}"
    )
    with h5py.File(path, "r") as f:  # plain h5py, as HDFView or MATLAB
        assert f.attrs["status"] == status
        assert {f[c].shape[0] for c in STREAMS["volume"]} == {n}  # whole samples only
        assert {f[c].shape[0] for c in STREAMS["wrench"]} == {nw}
        assert f["oct/frame_index"][()].tolist() == frames == list(range(n))
        for i in range(n):
            assert np.all(f["oct/volume"][i] == i), i
        record_ = json.loads(f.attrs["recovered"])
        assert record_["previous_status"] == "recording" and record_["flag_was_set"] is True
    due = [i for i, t in puts if t <= t_kill - 1_000_000_000]
    assert len(due) >= 60 and set(due) <= set(frames)  # nothing flushed before the kill was lost
    assert not reserve_path(path).exists()
    # it worked on a copy: the file as the kill left it is kept beside, byte for byte
    orig = path.with_name(path.name + ".orig")
    assert f"the file as it was is kept as {orig.name}" in done.stdout
    assert hashlib.sha256(orig.read_bytes()).hexdigest() == before
    assert not path.with_name(path.name + ".recovering").exists()
    with open_experiment(path) as e:
        assert (e.mode, e.status, e.n_volumes) == ("closed", status, n)
    again = _rig("recover", str(path))
    assert (
        again.returncode == 0
        and f"nothing to recover: closed with status {status!r}" in again.stdout
    )


def _killed(path, writer_process, frames: int = 60) -> str:
    """A file as kill -9 leaves it (flagged open for writing); its sha256."""
    _read_puts(writer_process, frames)
    os.kill(writer_process.pid, signal.SIGKILL)
    writer_process.wait(10)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _unchanged(path, sha: str) -> None:
    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha
    for suffix in (".recovering", ".orig"):
        assert not path.with_name(path.name + suffix).exists(), suffix


def test_recover_refuses_a_killed_file_that_was_then_cut_short_and_changes_nothing(
    path, writer_process
):
    _killed(path, writer_process)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # `head -c` of a killed file: it was grown 3.6x
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    done = _rig("recover", str(path))
    assert done.returncode == 3, done.stdout + done.stderr
    assert done.stderr.startswith(f"rig recover: {path}: truncated at byte {len(data) // 2} of ")
    assert "no write error of its writer is on record" in done.stderr
    assert "Traceback" not in done.stderr
    _unchanged(path, sha)


def test_a_recovery_that_fails_on_its_working_copy_leaves_the_file_unchanged(
    path, writer_process, monkeypatch
):
    import recorder.recover as rec

    sha = _killed(path, writer_process)

    def broken(*a, **k):
        raise RuntimeError("Unable to synchronously change a dataset's dimensions (checksum)")

    monkeypatch.setattr(rec, "finalize", broken)
    with pytest.raises(rec.RecoverError, match="checksum.*the file is unchanged"):
        rec.recover(path)
    _unchanged(path, sha)


def test_recover_without_room_for_a_working_copy_refuses_and_changes_nothing(
    path, writer_process, monkeypatch
):
    import recorder.diskspace
    import recorder.recover as rec

    sha = _killed(path, writer_process)
    monkeypatch.setattr(recorder.diskspace, "free_bytes", lambda folder: 4096)
    with pytest.raises(rec.RecoverError, match="no room for a working copy: 4096 bytes free"):
        rec.recover(path)
    _unchanged(path, sha)


def test_recover_refuses_a_file_a_live_process_is_writing(path, writer_process):
    _read_puts(writer_process, 30)
    done = _rig("recover", str(path))
    assert done.returncode == 3
    assert done.stderr.startswith(
        f"rig recover: {path}: still being written by process {writer_process.pid} ("
    )
    assert writer_process.poll() is None
    assert h5file.read_superblock(path).open_for_write  # untouched: still its writer's
    shown = _rig("inspect", str(path))
    assert f"being written now (process {writer_process.pid})" in shown.stdout


def _left_open_foreign(path: Path) -> Path:
    f = h5py.File(path.with_suffix(".tmp"), "w", libver="latest")
    f["images"] = np.zeros((4, 4))
    f.swmr_mode = True
    f.flush()
    path.write_bytes(path.with_suffix(".tmp").read_bytes())  # as a killed writer leaves it
    f.close()
    return path


@pytest.mark.parametrize(
    "kind, problem",
    [
        ("text", "not an HDF5 file (no HDF5 signature"),
        ("foreign", "not an experiment file: HDF5, but without the root attribute 'schema'"),
        ("truncated", "truncated at byte"),
        ("missing", "no such file"),
    ],
)
def test_recover_refuses_what_is_not_a_killed_experiment_file_and_changes_nothing(
    tmp_path, capsys, kind, problem
):
    p = tmp_path / "exp-000.h5"
    if kind == "text":
        p.write_text("not hdf5\n")
    elif kind == "foreign":
        _left_open_foreign(p)
    elif kind == "truncated":
        record(p, 40)
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    before = hashlib.sha256(p.read_bytes()).hexdigest() if p.exists() else None
    code = rig(["recover", str(p)])
    out, err = capsys.readouterr()
    assert code == 3 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"rig recover: {p}: {problem}"), err
    assert (hashlib.sha256(p.read_bytes()).hexdigest() if p.exists() else None) == before


FULL_DISK_SCRIPT = """
import sys, time, resource
sys.path.insert(0, {tests!r})
import recorder.writer
{setup}
from _recorder_helpers import make_writer, vol, wr
from recorder.recorder import Recorder
shape = (32, 32, 430)
errors = []
rec = Recorder(make_writer({path!r}, volume_shape=shape, flush_interval_s=0.05),
               on_error=errors.append).start()
t0, i = 10**12, 0
while not errors and i < 3000:
    rec.put_volume(vol(i, t0 + i * 16_666_667, shape))
    for k in range(8 * i, 8 * i + 8):
        rec.put_wrench(wr(k, t0 + k * 2_000_000), tip=(0.0, 0.0, 0.0))
    time.sleep(0.004)
    i += 1
print("errors", len(errors), errors[0] if errors else "")
counters = rec.close("complete")
print("status", rec.writer.status)
print("written", counters["volume"]["written"], "lost", counters["volume"].get("lost"))
print("outcome", rec.writer.outcome)
"""


def _fill_until_full(disk: Path, path: Path, mounted: bool, setup: str = ""):
    """Record into a 20 MB file system until it is full; the recording process must end by
    itself (the issue: it segfaulted, rc -11). Without a mount, RLIMIT_FSIZE (EFBIG) instead."""
    if not mounted:
        setup += "\nresource.setrlimit(resource.RLIMIT_FSIZE, (20 << 20, resource.RLIM_INFINITY))"
    code = FULL_DISK_SCRIPT.format(tests=str(ROOT / "tests"), path=str(path), setup=setup)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180,
                       cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return r, "No space left on device" if mounted else "File too large"


def test_a_full_disk_ends_the_recording_with_its_status_keeping_every_row_written(tmp_path):
    disk = tmp_path / "disk"
    with small_filesystem(disk, 20) as mounted:
        path = disk / "exp-000.h5"
        r, reason = _fill_until_full(disk, path, mounted)
        assert f"errors 1 {path}: write error while " in r.stdout and reason in r.stdout
        status = f"aborted: write error: {reason}"
        assert f"status {status}\n" in r.stdout
        written = int(re.search(r"written (\d+) lost (\d+)", r.stdout).group(1))
        with open_experiment(path) as e:
            assert e.status == status
            if mounted:  # the reserve made room: the file itself took its status, and closed
                assert e.mode == "closed"
                assert (
                    f"outcome file closed with status {status!r}, keeping {written} volumes"
                    in r.stdout
                )
            n = e.n_volumes
            assert n == written > 5
            assert e["oct/frame_index"].tolist() == list(range(n))
            for i in range(n):  # every row it holds was written; none is made up of zeros
                assert np.all(e.volume(i) == i), i
            assert e.events[-1][1] == "error" and reason in e.events[-1][2]
        if mounted:
            with h5py.File(path, "r") as f:
                assert f.attrs["status"] == status
                assert {f[c].shape[0] for c in STREAMS["volume"]} == {n}
        assert not reserve_path(path).exists()


def test_a_file_that_cannot_take_its_status_gets_a_sidecar_that_recover_applies(tmp_path):
    disk = tmp_path / "disk"
    with small_filesystem(disk, 20) as mounted:
        path = disk / "exp-000.h5"
        # the bounded child that finishes the file runs out of time: the sidecar is the fallback
        r, reason = _fill_until_full(
            disk, path, mounted, "recorder.writer.FINALIZE_TIMEOUT_S = 0.01"
        )
        status = f"aborted: write error: {reason}"
        assert "outcome the file could not take its final status" in r.stdout
        assert f"status {status!r} and the rows kept" in r.stdout
        side = json.loads(sidecar_path(path).read_text())
        assert side["status"] == status
        with pytest.raises(OSError, match="already open for write|truncated file"):
            h5py.File(path, "r")  # (EFBIG: its writer had allocated space it could not write)
        with open_experiment(path) as e:
            assert (e.mode, e.status) == ("writer gone", status)
            n = e.n_volumes
            assert n == side["rows"]["oct/volume"] > 5
            assert e.events[-1][1] == "error" and reason in e.events[-1][2]
        shown = _rig("inspect", str(path))
        assert "its writer hit a write error" in shown.stdout and status in shown.stdout
        done = _rig("recover", str(path))
        assert done.returncode == 0, done.stderr
        with h5py.File(path, "r") as f:
            assert f.attrs["status"] == status
            assert {f[c].shape[0] for c in STREAMS["volume"]} == {n}
            for i in range(n):
                assert np.all(f["oct/volume"][i] == i), i
        assert not sidecar_path(path).exists()

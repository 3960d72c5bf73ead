"""The truth file: the layout of docs/design.md exactly, thread-safe appends, readable while written."""

from __future__ import annotations

import threading
import time

import h5py
import numpy as np
import pytest

from mocks.truth import TruthWriter, open_truth

EXPECTED = {
    "tip/t_ns": ("int64", (0,)),
    "tip/force": ("float64", (0, 3)),
    "tip/indentation": ("float64", (0,)),
    "netft/t_send_ns": ("int64", (0,)),
    "netft/rdt_sequence": ("uint32", (0,)),
    "netft/ft_sequence": ("uint32", (0,)),
    "netft/counts": ("int32", (0, 6)),
    "netft/wrench_true": ("float64", (0, 6)),
    "oct/t_send_ns": ("int64", (0,)),
    "oct/frame_index": ("int64", (0,)),
    "oct/t_mid_ns": ("int64", (0,)),
    "hexapod/t_recv_ns": ("int64", (0,)),
    "hexapod/command": ("|S256", (0,)),
}
# Beyond the base layout (documented in mocks/truth.py): when the mock really emitted a record.
EXTENSIONS = {"netft/t_emit_ns": ("int64", (0,))}


@pytest.fixture
def writer(tmp_path):
    w = TruthWriter(tmp_path / "truth.h5", flush_interval_s=0.05)
    yield w
    w.close()


def test_layout_is_the_design_schema_plus_documented_extensions(writer):
    writer.flush()
    with h5py.File(writer.path, "r", libver="latest", swmr=True) as f:
        assert int(f.attrs["schema"]) == 1
        found = {}
        f.visititems(lambda n, o: found.update({n: o}) if isinstance(o, h5py.Dataset) else None)
        assert sorted(found) == sorted(EXPECTED | EXTENSIONS)
        for name, (dtype, shape) in (EXPECTED | EXTENSIONS).items():
            assert (str(found[name].dtype), found[name].shape) == (dtype, shape), name
        assert f["tip/force"].attrs["units"] == "N"
        assert f["tip/indentation"].attrs["units"] == "mm"
        assert f["oct/t_mid_ns"].attrs["units"] == "ns"


def test_rows_round_trip_with_their_values(writer):
    writer.tip(10, [0.1, -0.2, 0.3], 1.5)
    writer.netft_sent(20, 7, 0xFFFFFFFF, [1, -2, 3, -4, 5, -6], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    writer.oct_sent(30, 42, 25)
    writer.hexapod_command(40, "MOV X 1.5 Z -12")
    writer.hexapod_command(41, "#24")
    writer.close()
    tr = open_truth(writer.path)
    assert tr["tip/t_ns"].tolist() == [10]
    assert tr.tip.force.tolist() == [[0.1, -0.2, 0.3]]
    assert tr.tip.indentation.tolist() == [1.5]
    assert tr.netft.rdt_sequence.tolist() == [7]
    assert tr["netft/t_emit_ns"].tolist() == [20]  # not given: the scheduled send time
    assert tr.netft.ft_sequence.tolist() == [0xFFFFFFFF]
    assert tr.netft.counts.tolist() == [[1, -2, 3, -4, 5, -6]]
    assert np.allclose(tr.netft.wrench_true, [[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]])
    assert (tr.oct.t_send_ns.tolist(), tr.oct.frame_index.tolist(), tr.oct.t_mid_ns.tolist()) == (
        [30],
        [42],
        [25],
    )
    assert tr.hexapod.command.tolist() == ["MOV X 1.5 Z -12", "#24"]
    assert tr.hexapod.t_recv_ns.tolist() == [40, 41]


def test_appends_from_many_threads_all_arrive_intact(writer):
    def work(k):
        for i in range(500):
            writer.tip(k * 1000 + i, [k, i, 0], float(i))
            writer.oct_sent(k * 1000 + i, i, k)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    writer.close()
    tr = open_truth(writer.path)
    assert len(tr.tip.t_ns) == 2000 and len(tr.oct.t_send_ns) == 2000
    # each row stayed whole: force[1] == indentation == frame index for every row
    order = np.argsort(tr.tip.t_ns)
    assert np.array_equal(tr.tip.force[order, 1], tr.tip.indentation[order])
    assert np.array_equal(tr.tip.force[order, 0], tr.tip.t_ns[order] // 1000)


def test_reader_sees_rows_while_the_file_is_still_written(writer):
    for i in range(100):
        writer.tip(i, [0, 0, i], 0.0)
    deadline = time.monotonic() + 5
    n = 0
    while time.monotonic() < deadline and n < 100:
        n = len(open_truth(writer.path).tip.t_ns)
        time.sleep(0.02)
    assert n == 100
    writer.tip(100, [0, 0, 100], 0.0)  # still writable after a reader looked


def test_long_command_is_truncated_and_counted(writer):
    writer.hexapod_command(1, "MOV " + "X 1.0 " * 100)
    writer.close()
    tr = open_truth(writer.path)
    assert len(tr.hexapod.command[0]) == 255
    with h5py.File(writer.path, "r") as f:
        assert int(f.attrs["truncated_commands"]) == 1


def test_close_stops_the_flush_thread_and_is_idempotent(writer):
    writer.close()
    writer.close()
    assert not writer._thread.is_alive()


def test_a_file_of_another_schema_is_refused(tmp_path):
    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        f.attrs["schema"] = 7
    with pytest.raises(ValueError, match="schema = 7, expected 1"):
        open_truth(p)

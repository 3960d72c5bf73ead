"""ReplayGrabber: a recorded experiment's volumes, in order, at their recorded rate."""

from __future__ import annotations

import time

import h5py
import numpy as np
import pytest

from drivers import oct as droct
from drivers.oct import OCTError, ReplayGrabber

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("no_threads_left")]


PERIOD = 16_666_667


def write_experiment(path, n=30, gaps=(), shape=(4, 5, 6)) -> dict:
    """A minimal schema-1 file holding the /oct group (the recorder's layout)."""
    rng = np.random.default_rng(0)
    index = np.arange(n + len(gaps), dtype=np.int64)
    index = np.array([i for i in index if i not in set(gaps)][:n])
    t_ns = 5_000_000_000 + index * PERIOD
    vols = rng.integers(0, 65535, size=(n, *shape), dtype=np.uint16)
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = 1
        g = f.create_group("oct")
        g.create_dataset("volume", data=vols, chunks=(1, *shape))
        g.create_dataset("frame_index", data=index)
        g.create_dataset("t_ns", data=t_ns).attrs["units"] = "ns"
        g.create_dataset("t_recv_ns", data=t_ns + 9_000_000)
    return {"index": index, "t_ns": t_ns, "vols": vols}


def replay_all(g: ReplayGrabber) -> list:
    with g:
        g.start()
        return list(g)


def test_replays_every_volume_in_order_with_its_data(tmp_path):
    rec = write_experiment(tmp_path / "e.h5")
    vols = replay_all(ReplayGrabber(tmp_path / "e.h5", realtime=False))
    assert [v.frame_index for v in vols] == rec["index"].tolist()
    for v, want in zip(vols, rec["vols"], strict=True):
        np.testing.assert_array_equal(v.data, want)
    assert all(not v.data.flags.writeable for v in vols)


def test_gaps_in_the_recording_count_as_dropped(tmp_path):
    write_experiment(tmp_path / "e.h5", n=20, gaps=(3, 4, 11))
    g = ReplayGrabber(tmp_path / "e.h5", realtime=False)
    vols = replay_all(g)
    assert len(vols) == 20 and g.counters["dropped"] == 3 and g.counters["received"] == 20


def test_realtime_replay_never_runs_ahead_of_the_recorded_times(tmp_path):
    rec = write_experiment(tmp_path / "e.h5", n=30)
    g = ReplayGrabber(tmp_path / "e.h5", realtime=True)
    vols = replay_all(g)
    recv = np.array([v.t_recv_ns for v in vols])
    planned = rec["t_ns"] - rec["t_ns"][0]
    assert np.all(recv - recv[0] >= planned - 2_000_000)  # never early (2 ms for the start)
    span = (rec["t_ns"][-1] - rec["t_ns"][0]) / 1e9
    assert (recv[-1] - recv[0]) / 1e9 >= span - 0.002


def test_rebased_times_keep_the_recorded_spacing_on_this_runs_clock(tmp_path):
    rec = write_experiment(tmp_path / "e.h5", n=10)
    before = time.monotonic_ns()
    vols = replay_all(ReplayGrabber(tmp_path / "e.h5", realtime=True, speed=4.0))
    t = np.array([v.t_ns for v in vols])
    np.testing.assert_array_equal(t - t[0], rec["t_ns"] - rec["t_ns"][0])
    assert t[0] >= before and vols[0].t_device_ns == t[0]


def test_without_rebase_times_are_the_recorded_ones(tmp_path):
    rec = write_experiment(tmp_path / "e.h5", n=10)
    vols = replay_all(ReplayGrabber(tmp_path / "e.h5", realtime=False))
    assert [v.t_ns for v in vols] == rec["t_ns"].tolist()


def test_stop_ends_a_realtime_replay_early(tmp_path):
    write_experiment(tmp_path / "e.h5", n=600)
    g = ReplayGrabber(tmp_path / "e.h5", realtime=True)
    with g:
        g.start()
        assert g.get(timeout=2) is not None
        g.stop()
        assert not g.running and not g.done
    assert g.counters["received"] < 600


def test_offline_replay_waits_for_a_slow_reader_and_drops_nothing(tmp_path):
    rec = write_experiment(tmp_path / "e.h5", n=40)
    g = ReplayGrabber(tmp_path / "e.h5", realtime=False, queue_size=4)
    got = []
    with g:
        g.start()
        for v in g:
            got.append(v.frame_index)
            time.sleep(0.002)
    assert got == rec["index"].tolist() and g.counters["overflow"] == 0


def test_listener_sees_each_replayed_volume(tmp_path):
    rec = write_experiment(tmp_path / "e.h5", n=12)
    seen = []
    g = ReplayGrabber(tmp_path / "e.h5", realtime=False)
    g.add_listener(lambda v: seen.append(v.frame_index))
    replay_all(g)
    assert seen == rec["index"].tolist()


def test_missing_dataset_is_named(tmp_path):
    with h5py.File(tmp_path / "bad.h5", "w") as f:
        f.create_dataset("oct/volume", data=np.zeros((1, 2, 2, 2), np.uint16))
    with pytest.raises(OCTError, match="/oct/frame_index missing"):
        ReplayGrabber(tmp_path / "bad.h5").open()


def test_missing_file_is_named(tmp_path):
    with pytest.raises(OCTError, match="nope.h5"):
        ReplayGrabber(tmp_path / "nope.h5").open()


def test_config_url_picks_replay_or_stream(tmp_path):
    write_experiment(tmp_path / "e.h5", n=3)
    section = {
        "url": f"replay://{tmp_path / 'e.h5'}",
        "shape": [32, 32, 430],
        "rate_hz": 60.0,
        "latency_offset_ns": 0,
        "connect_timeout_s": 3.0,
        "reconnect_backoff_s": 0.2,
        "reconnect_max_s": 5.0,
        "queue_size": 240,
    }
    g = droct.from_config(section)
    assert isinstance(g, ReplayGrabber) and g.path == str(tmp_path / "e.h5")
    s = droct.from_config({**section, "url": "tcp://127.0.0.1:9"})
    assert isinstance(s, droct.StreamGrabber) and (s.host, s.port) == ("127.0.0.1", 9)

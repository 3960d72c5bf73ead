"""A frozen OCT picture (issue #21): one payload repeated under fresh headers passes every check of
the stream, so the recorder would label it as valid and, with `--no-sensor`, the estimates made
from it would be the session's only protection. Its labels are not valid, and a run as long as a
stale stream stops the hexapod where estimates protect, and only there."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from _recorder_helpers import SHAPE, make_writer, wr

from drivers.oct.stream import StreamVolume
from recorder import open_experiment
from recorder.recorder import Recorder
from rig import safety
from rig.config import load
from rig.protection import FrozenPicture, SafetyPath
from rig.safety import StopLatch

MS = 1_000_000
P = 2 * MS  # wrench period, 500 Hz
OCT = 16_666_667  # 60 Hz


def frozen_stream(n: int, frozen: range, shape=SHAPE) -> list[StreamVolume]:
    """n volumes, those in `frozen` repeating the payload before them (as the grabber flags
    them: their place in the run)."""
    out, run, data = [], 0, None
    for i in range(n):
        run = run + 1 if i in frozen else 0
        if not run:
            data = np.full(shape, i + 1, np.uint16)
        t = 10**12 + i * OCT + MS
        out.append(StreamVolume(i, i * OCT, t + 3 * MS, t, data, repeated=run))
    return out


def test_labels_of_repeated_volumes_are_nan_and_not_valid_though_the_wrench_covers_them(tmp_path):
    path = tmp_path / "exp-000.h5"
    rec = Recorder(make_writer(path), wrench_period_ns=P).start()
    t0 = 10**12
    for k in range(250):  # 0.5 s of wrench: every volume below is bracketed
        rec.put_wrench(wr(k, t0 + k * P), tip=(0.0, 0.0, 0.001 * k))
    for v in frozen_stream(20, range(5, 12)):
        rec.put_volume(v)
    counters = rec.close("complete")
    with open_experiment(path) as e:
        valid = np.asarray(e["label/valid"])
        force = np.asarray(e["label/force"])
        vector = np.asarray(e["label/force_vector"])
        assert e["oct/frame_index"].tolist() == list(range(20))
    repeated = np.isin(np.arange(20), np.arange(5, 12))
    assert valid.tolist() == (~repeated).tolist()
    assert np.isnan(force[repeated]).all() and np.isnan(vector[repeated]).all()
    assert np.isfinite(force[~repeated]).all()
    assert counters["labels"] == {"valid": 13, "invalid": 7, "repeated": 7}


def feed(check, latch: StopLatch, vols) -> int | None:
    """The frame_index of the volume that latched the stop, or None."""
    for v in vols:
        check(v)
        if latch.is_set():
            return v.frame_index
    return None


def test_a_frozen_run_longer_than_the_stale_period_trips_where_estimates_protect():
    stops = []
    latch = StopLatch(lambda: stops.append("#24"))
    check = FrozenPicture(latch, max_run=12, stop=True)
    # 12 repeats (as long as the stale period) pass; the 13th is a stale picture
    assert feed(check, latch, frozen_stream(30, range(3, 3 + 12))) is None
    assert feed(check, latch, frozen_stream(30, range(3, 3 + 20))) == 3 + 12
    assert stops == ["#24"]
    assert latch.cause == safety.FROZEN_VOLUME == "frozen volume stream"
    assert (
        "frame_index 15" in latch.tripped.detail
        and "volume_stale_periods = 12" in latch.tripped.detail
    )


def test_without_estimates_a_frozen_run_stops_nothing_but_is_measured():
    stops = []
    latch = StopLatch(lambda: stops.append("#24"))
    check = FrozenPicture(latch, max_run=12, stop=False)
    assert feed(check, latch, frozen_stream(60, range(3, 50))) is None
    assert stops == [] and check.longest_run == 47


class FakeGrabber:
    """The listener face of a FrameGrabber: what the safety path registers on it."""

    def __init__(self):
        self.listeners = []

    def add_listener(self, fn) -> None:
        self.listeners.append(fn)

    def deliver(self, vol) -> None:
        for fn in self.listeners:
            fn(vol)


def assembled(require_estimates: bool):
    stops = []
    devices = SimpleNamespace(
        hexapod=SimpleNamespace(stop_now=lambda: stops.append("#24")),
        sensor=None,  # --no-sensor
        oct=FakeGrabber(),
    )
    cfg = load(overrides={"safety": {"volume_stale_periods": 5}})
    path = SafetyPath.assemble(cfg, devices, require_estimates=require_estimates)
    return path, devices.oct, stops


def test_the_assembled_path_stops_a_frozen_stream_after_volume_stale_periods_only_if_estimates_required():
    for required, expect in ((True, ["#24"]), (False, [])):
        path, grabber, stops = assembled(required)
        try:
            for v in frozen_stream(20, range(2, 15)):
                grabber.deliver(v)
                if path.latch.is_set():
                    break
            assert stops == expect, required
            if required:
                assert path.latch.cause == safety.FROZEN_VOLUME
                assert (
                    "frame_index 7:" in path.latch.tripped.detail
                )  # 2 is the 1st repeat, 7 the 6th
            else:
                assert path.latch.tripped is None and path.frozen.longest_run == 13
        finally:
            path.close()

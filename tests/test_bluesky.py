"""rig.bluesky with a real RunEngine against the mock rig (in its own process), judged by its truth.

One connected `RigDevices` serves the module, in order: a z scan into the phantom against the
true tip force, the volume reading, refused and stopped moves, a scan past the force limit (the
latch stops it, not the RunEngine), a suspender on the latch, and `record_experiment` with the
file its documents announce.
"""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import bluesky.plan_stubs as bps
import bluesky.plans as bp
import h5py
import numpy as np
import pytest
from bluesky import RunEngine
from bluesky.run_engine import call_in_bluesky_event_loop
from bluesky.suspenders import SuspendBoolHigh
from bluesky.utils import FailedStatus
from ophyd_async.core import init_devices

from mocks.truth import open_truth
from recorder import open_experiment
from rig import safety
from rig.bluesky import LatchTripped, MoveStopped, RigDevices
from rig.bluesky.plans import ExperimentNotComplete, record_experiment
from rig.devices import SessionError
from tests._session_helpers import FAST, PATIENT, ChildMockRig, interp_rows, merged

# experiments shallow enough (1-1.2 mm past contact) that the default 1.5 N limit is not reached
SHALLOW = {"session": {"depth_min_mm": 1.0, "depth_max_mm": 1.2}}


class Docs:
    """Every document the RunEngine emits, by name."""

    def __init__(self) -> None:
        self.all: list[tuple[str, dict]] = []

    def __call__(self, name: str, doc: dict) -> None:
        self.all.append((name, doc))

    def of(self, name: str) -> list[dict]:
        return [d for n, d in self.all if n == name]

    def clear(self) -> None:
        self.all.clear()


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bluesky")
    mock = ChildMockRig(tmp)
    RE = RunEngine({})
    docs = Docs()
    RE.subscribe(docs)
    rig = None
    try:
        cfg = mock.config().replace(**merged(FAST, SHALLOW, PATIENT))
        with init_devices():
            rig = RigDevices(cfg, out_dir=tmp / "runs", session_id="bs")
        yield {"RE": RE, "docs": docs, "rig": rig, "mock": mock, "tmp": tmp}
    finally:
        if rig is not None:
            rig.close()
        mock.close()


def truth_until(mock, t_ns: int, timeout_s: float = 10.0, frame: int | None = None):
    """The live truth file once its rows up to t_ns (and the volume `frame`) are there and stay
    the same in a second read: a SWMR reader can see a flush in progress, its rows resized but
    not yet written (and one flush of a starved mock can hold many of them)."""
    deadline = time.monotonic() + timeout_s
    before = None
    while True:
        truth = open_truth(mock.truth_path)
        tip_t = truth["tip/t_ns"]
        frames = truth["oct/frame_index"]
        ready = len(tip_t) and int(tip_t[-1]) > t_ns + 300_000_000
        ready = ready and (frame is None or (len(frames) and int(frames[-1]) > frame))
        if ready:
            n = int(np.searchsorted(tip_t, t_ns + 100_000_000))
            if before is not None and np.array_equal(before[:n], truth["tip/force"][:n]):
                return truth
            before = truth["tip/force"]
        if time.monotonic() > deadline:
            raise AssertionError(f"the truth file did not settle past t_ns {t_ns} in {timeout_s} s")
        time.sleep(0.3)


def commands_since(mock, t_ns: int) -> list[str]:
    truth = truth_until(mock, time.monotonic_ns())
    cmds, t = truth["hexapod/command"], truth["hexapod/t_recv_ns"]
    return [str(c) for c in cmds[t >= t_ns]]


def test_the_rig_connects_referenced_and_tared_out_of_contact(bench):
    rig = bench["rig"]
    rt = rig.runtime
    assert all(rt.devices.hexapod.driver.referenced().values())
    assert not rt.latch.is_set(), rt.latch.tripped
    assert rt.height_above_surface(np.asarray(tuple(rt.devices.hexapod.position()))) > 1.0
    # tared: the limit's own force chain reads ~0 out of contact (the mock box has a bias)
    RE, docs = bench["RE"], bench["docs"]
    docs.clear()
    RE(bp.count([rig.force, rig.latch]))
    (ev,) = docs.of("event")
    assert abs(ev["data"]["rig-force-magnitude"]) < 0.01
    assert ev["data"]["rig-latch-tripped"] is False
    assert {"rig-force-fx", "rig-force-fy", "rig-force-fz", "rig-force-t_ns"} <= set(ev["data"])


def test_a_z_scan_into_the_phantom_reads_the_true_tip_force_within_10_mN(bench):
    RE, docs, rig, mock = bench["RE"], bench["docs"], bench["rig"], bench["mock"]
    docs.clear()
    RE(bp.scan([rig.force], rig.hexapod.z, -11.7, -12.6, 4))
    (stop,) = docs.of("stop")
    assert stop["exit_status"] == "success"
    events = docs.of("event")
    assert len(events) == 4
    z = np.array([e["data"]["rig-hexapod-z"] for e in events])
    assert np.allclose(z, np.linspace(-11.7, -12.6, 4), atol=0.01)  # the readback, on target
    t_ns = np.array([e["data"]["rig-force-t_ns"] for e in events])
    got = np.array([[e["data"][f"rig-force-f{a}"] for a in "xyz"] for e in events])
    truth = truth_until(mock, int(t_ns.max()))
    true = interp_rows(t_ns.astype(float), truth["tip/t_ns"].astype(float), truth["tip/force"])
    err_mn = 1000 * np.abs(got - true)
    assert err_mn.max() < 10.0, f"errors against the truth (mN): {err_mn.round(2)}"
    assert np.linalg.norm(true[-1]) > 0.1  # the last point really pressed into the phantom
    mag = np.array([e["data"]["rig-force-magnitude"] for e in events])
    assert np.allclose(mag, np.linalg.norm(got, axis=1))


def test_the_volume_reading_is_the_next_volume_with_its_depth_map(bench):
    RE, docs, rig, mock = bench["RE"], bench["docs"], bench["rig"], bench["mock"]
    docs.clear()
    RE(bp.count([rig.volume], 2))
    events = docs.of("event")
    (desc,) = docs.of("descriptor")
    assert desc["data_keys"]["rig-volume-depth_map"]["shape"] == [32, 32]
    frames = [e["data"]["rig-volume-frame_index"] for e in events]
    assert frames[1] > frames[0] >= 0
    dmap = np.asarray(events[-1]["data"]["rig-volume-depth_map"])
    assert dmap.shape == (32, 32) and 0.0 <= dmap.min() <= dmap.max() <= 1.0 and dmap.max() > 0
    truth = truth_until(mock, int(events[-1]["data"]["rig-volume-t_ns"]), frame=frames[-1])
    i = np.searchsorted(truth["oct/frame_index"], frames[-1])
    err_ms = abs(events[-1]["data"]["rig-volume-t_ns"] - int(truth["oct/t_mid_ns"][i])) / 1e6
    # the reading carries its frame's mid-acquisition time: within half a period of the truth,
    # where its arrival (half a period or more after) or the next frame would not be. How close
    # the de-jittered time comes (0.1-1.4 ms here on a quiet host: the floor of the mock's send
    # delays, which rises with load) is the grabber's, tested in test_oct_stream and test_session
    assert err_ms < 1000 / 60 / 2, f"volume t_ns {err_ms:.3f} ms from the true mid-acquisition time"


def test_a_tare_in_contact_is_refused_and_one_out_of_contact_reads_zero(bench):
    RE, docs, rig = bench["RE"], bench["docs"], bench["rig"]
    RE(bps.mv(rig.hexapod.z, -12.5))  # the tip in the phantom
    with pytest.raises(SessionError, match=r"tare refused: .*\(session\.surface_z_mm = -12 mm\)"):
        rig.tare()
    RE(bps.mv(rig.hexapod.z, -10.0))
    bias = rig.tare()
    assert bias.shape == (6,) and np.all(np.isfinite(bias))
    docs.clear()
    RE(bp.count([rig.force]))
    assert abs(docs.of("event")[0]["data"]["rig-force-magnitude"]) < 0.01


def test_a_move_outside_the_workspace_is_refused_before_any_command(bench):
    RE, rig, mock = bench["RE"], bench["rig"], bench["mock"]
    t0 = time.monotonic_ns()
    with pytest.raises(FailedStatus, match="Z = -25 outside the workspace"):
        RE(bps.mv(rig.hexapod.z, -25.0))
    with pytest.raises(FailedStatus, match="W = 15 outside the workspace"):
        RE(bps.mv(rig.hexapod, {"z": -11.0, "w": 15.0}))
    assert not [c for c in commands_since(mock, t0) if c.startswith("MOV")]
    assert not rig.runtime.latch.is_set()  # a refused move is not a stop


def test_stop_sends_the_immediate_stop_and_fails_the_move_without_tripping_the_latch(bench):
    rig, mock = bench["rig"], bench["mock"]
    t0 = time.monotonic_ns()

    async def move_and_stop():
        status = rig.hexapod.z.set(5.0)  # about 17 mm up: over a second at 10 mm/s
        await asyncio.sleep(0.3)
        await rig.hexapod.z.stop(success=False)
        with pytest.raises(MoveStopped):
            await status
        return await rig.hexapod.z.refresh()

    z = call_in_bluesky_event_loop(move_and_stop(), timeout=20)
    assert z < 4.0  # stopped on the way
    assert "#24" in commands_since(mock, t0)
    assert not rig.runtime.latch.is_set()
    bench["RE"](bps.mv(rig.hexapod.z, -11.0))  # and the next move goes
    assert abs(call_in_bluesky_event_loop(rig.hexapod.z.refresh()) + 11.0) < 0.01


def test_a_stop_while_the_move_reads_its_pose_sends_no_mov_and_fails_the_move(bench, monkeypatch):
    """A stop that comes before the MOV is sent (the move still reading its start pose, slow on
    a busy host) was overwritten by the move's own start: the move then went through (found
    when a slow spell made the test above see no MoveStopped)."""
    rig, mock = bench["rig"], bench["mock"]
    motion = rig.hexapod.z._motion
    hx = rig.runtime.devices.hexapod
    real = hx.position
    z0 = call_in_bluesky_event_loop(rig.hexapod.z.refresh())

    def slow_position():
        time.sleep(0.5)
        return real()

    t0 = time.monotonic_ns()

    async def stop_early():
        motion._pose = None  # not the cached pose: the move asks the controller
        monkeypatch.setattr(hx, "position", slow_position)
        status = rig.hexapod.z.set(z0 + 3.0)
        await asyncio.sleep(0.1)  # the move is reading its pose
        await rig.hexapod.z.stop(success=False)
        with pytest.raises(MoveStopped, match="before its MOV"):
            await status

    call_in_bluesky_event_loop(stop_early(), timeout=20)
    monkeypatch.undo()
    cmds = commands_since(mock, t0)
    assert "#24" in cmds and not any(c.startswith("MOV") for c in cmds), cmds
    assert abs(call_in_bluesky_event_loop(rig.hexapod.z.refresh()) - z0) < 0.01
    assert not rig.runtime.latch.is_set()


def test_a_scan_past_the_force_limit_is_stopped_by_the_latch_and_fails_the_run(bench):
    RE, docs, rig, mock = bench["RE"], bench["docs"], bench["rig"], bench["mock"]
    rt = rig.runtime
    docs.clear()
    t0 = time.monotonic_ns()
    with pytest.raises(FailedStatus, match="stop latch is tripped .force limit"):
        RE(bp.scan([rig.force], rig.hexapod.z, -12.0, -18.0, 4))
    (stop,) = docs.of("stop")
    assert stop["exit_status"] != "success" and "force limit" in stop["reason"]
    trip = rt.latch.tripped
    assert trip is not None and trip.cause == safety.FORCE_LIMIT
    cmds = commands_since(mock, t0)
    assert "#24" in cmds
    assert not any(c.startswith("MOV") and "-18" in c for c in cmds)  # never commanded further
    z = rt.devices.hexapod.position().z
    assert -16.0 < z < -12.0  # stopped between the points, where the force passed the limit
    assert call_in_bluesky_event_loop(rig.latch.tripped.get_value()) is True
    assert call_in_bluesky_event_loop(rig.latch.cause.get_value()) == safety.FORCE_LIMIT
    # while it is set, nothing moves and no experiment starts
    t1 = time.monotonic_ns()
    with pytest.raises(FailedStatus, match="stop latch is tripped"):
        RE(bps.mv(rig.hexapod.z, -11.0))
    with pytest.raises(LatchTripped):
        RE(record_experiment(rig, "sine", 1.0, seed=1))
    assert not [c for c in commands_since(mock, t1) if c.startswith("MOV")]
    # the operator's clear backs the tip out along the needle
    assert rig.clear_latch("tester") == trip
    assert not rt.latch.is_set()
    assert rt.devices.hexapod.position().z == pytest.approx(z + 2.0, abs=0.05)
    assert call_in_bluesky_event_loop(rig.latch.tripped.get_value()) is False


def test_a_suspender_on_the_latch_holds_the_plan_until_the_operator_clears_it(bench):
    RE, docs, rig = bench["RE"], bench["docs"], bench["rig"]
    rt = rig.runtime
    suspender = SuspendBoolHigh(rig.latch.tripped)
    RE.install_suspender(suspender)
    marks: dict[str, float] = {}

    def trip() -> None:
        marks["trip"] = time.time()
        rt.latch.trip(safety.OPERATOR, "test: the operator's stop")

    def clear() -> None:
        marks["clear"] = time.time()
        rig.clear_latch("tester", retract=False)

    docs.clear()
    timers = [threading.Timer(0.3, trip), threading.Timer(1.5, clear)]
    for t in timers:
        t.start()
    try:
        RE(bp.count([rig.force], 8, delay=0.1))
    finally:
        for t in timers:
            t.cancel()
        RE.remove_suspender(suspender)
    (stop,) = docs.of("stop")
    assert stop["exit_status"] == "success"
    times = np.array([e["time"] for e in docs.of("event")])
    assert len(times) >= 8  # a reading cut short by the suspension is taken again
    held = (times > marks["trip"] + 0.25) & (times < marks["clear"])
    assert not held.any(), "a reading was taken while the latch was set"
    assert (times > marks["clear"]).any()
    assert not rt.latch.is_set()


def test_record_experiment_announces_the_experiment_file_it_records(bench):
    RE, docs, rig = bench["RE"], bench["docs"], bench["rig"]
    docs.clear()
    RE(record_experiment(rig, "sine", 2.0, seed=3))
    (start,) = docs.of("start")
    (stop,) = docs.of("stop")
    assert stop["exit_status"] == "success"
    assert start["plan_name"] == "record_experiment" and start["experiment"]["duration_s"] == 2.0
    (exp_event,) = [e for e in docs.of("event") if "rig-experiment-status" in e["data"]]
    assert exp_event["data"]["rig-experiment-status"] == "complete"
    path = Path(exp_event["data"]["rig-experiment-path"])
    resources = docs.of("stream_resource")
    datums = {d["stream_resource"]: d for d in docs.of("stream_datum")}
    keys = {k: v for d in docs.of("descriptor") for k, v in d["data_keys"].items()}
    assert {r["data_key"] for r in resources} >= {"force_t_ns", "force_tip", "oct_volume"}
    with h5py.File(path, "r") as f:  # plain h5py: the file is closed and complete
        for r in resources:
            assert r["mimetype"] == "application/x-hdf5" and r["run_start"] == start["uid"]
            assert r["uri"] == path.resolve().as_uri()
            ds = f[r["parameters"]["dataset"]]
            assert keys[r["data_key"]]["external"] == "STREAM:"
            assert keys[r["data_key"]]["shape"][1:] == list(ds.shape[1:])
            assert datums[r["uid"]]["indices"] == {"start": 0, "stop": ds.shape[0]}
        tip = f["force/tip"][:]
    e = open_experiment(path)
    try:
        assert e.status == "complete"
        # 2 s at 500 Hz (the counts and their timing are test_session's: a starved mock on a
        # loaded machine sends its volumes late, in bursts)
        assert 900 <= e.n_wrench <= 1100 and e.n_volumes > 0
        assert np.array_equal(e["force/tip"], tip)
        assert np.abs(tip).max() > 0.1  # the needle really pressed in
    finally:
        e.close()
    assert rig.runtime.devices.hexapod.position().z > -12.0  # retracted after the experiment


@pytest.mark.parametrize("suspender", [False, True], ids=["plain", "with-suspender"])
def test_a_stopped_experiment_announces_its_file_and_fails_the_run(bench, monkeypatch, suspender):
    """Without a suspender the plan fails on the status; with one on the latch the RunEngine
    cannot suspend an experiment (no checkpoint: it is never replayed) and aborts the run."""
    RE, docs, rig = bench["RE"], bench["docs"], bench["rig"]
    rt = rig.runtime

    def stop_soon(plan) -> None:  # an operator's stop while the file is recording
        threading.Timer(0.3, rt.latch.trip, (safety.OPERATOR, "test: stop")).start()

    monkeypatch.setattr(rt.procedure, "on_experiment_start", stop_soon)
    sus = SuspendBoolHigh(rig.latch.tripped)
    if suspender:
        RE.install_suspender(sus)
    docs.clear()
    try:
        with pytest.raises(ExperimentNotComplete if not suspender else Exception):
            RE(record_experiment(rig, "sine", 2.0, seed=4))
    finally:
        RE.clear_suspenders()
        monkeypatch.undo()
    (stop,) = docs.of("stop")
    assert stop["exit_status"] in (("abort", "fail") if suspender else ("fail",))
    if not suspender:
        assert "stopped: operator" in stop["reason"]
    uris = {r["uri"] for r in docs.of("stream_resource")}
    assert len(uris) == 1  # the stopped experiment's file is announced all the same
    (exp_event,) = [e for e in docs.of("event") if "rig-experiment-status" in e["data"]]
    assert exp_event["data"]["rig-experiment-status"] == "stopped: operator"
    e = open_experiment(Path(urlparse(uris.pop()).path))
    try:
        assert e.status == "stopped: operator"
        assert e.n_wrench > 0
    finally:
        e.close()
    assert rig.clear_latch("tester") is not None
    assert not rt.latch.is_set()


def test_the_devices_name_the_extra_when_ophyd_async_is_missing(monkeypatch):
    import rig.bluesky as rb

    monkeypatch.setitem(sys.modules, "ophyd_async", None)
    monkeypatch.delitem(sys.modules, "rig.bluesky.devices", raising=False)
    with pytest.raises(ImportError, match=r"pip install 'octforce-rig\[bluesky\]'"):
        rb.RigDevices  # noqa: B018

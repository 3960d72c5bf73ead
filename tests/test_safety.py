"""The latched stop path: first trip wins, the stop goes out before anything is recorded, the
measured-force check and the watchdogs trip it, and only a named operator clears it."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from mocks.truth import open_truth
from recorder import open_experiment
from recorder.transform import ForceChain, GravityCompensation, ToolTransform
from rig import safety
from rig.safety import EstimateMonitor, ForceLimitMonitor, StopLatch, Watchdog
from tests._session_helpers import FAST, LIGHT_OCT, NO_LIMIT, PATIENT, later, merged, run_session


def _sample(seq: int, fz: float) -> SimpleNamespace:
    return SimpleNamespace(
        t_ns=time.monotonic_ns(),
        t_recv_ns=time.monotonic_ns(),
        rdt_sequence=seq,
        ft_sequence=1000 + seq,
        status=0,
        counts=(0,) * 6,
        wrench=(0.0, 0.0, fz, 0.0, 0.0, 0.0),
    )


def _chain(mass_kg: float = 0.0, rotation=None) -> ForceChain:
    """The real force chain with an identity tip transform (or the given rotation)."""
    tip = ToolTransform(np.eye(3) if rotation is None else rotation, (0.0, 0.0, 0.0))
    return ForceChain(tip, GravityCompensation(mass_kg, (0.0, 0.0, 0.0)))


def test_stop_now_runs_before_the_trip_is_recorded_and_only_once():
    order: list[str] = []
    latch = StopLatch(lambda: order.append("stop"), lambda trip: order.append(f"rec:{trip.cause}"))
    assert latch.trip("force limit", "a", 5) is True
    assert latch.trip("operator", "b", 6) is False
    assert order == ["stop", "rec:force limit"]
    assert latch.is_set() and latch.cause == "force limit"
    assert latch.status == "stopped: force limit"
    assert latch.tripped == safety.Trip(5, "force limit", "a")


def test_concurrent_trips_latch_exactly_one_cause():
    stops: list[int] = []
    latch = StopLatch(lambda: stops.append(1))
    barrier = threading.Barrier(8)
    results: list[bool] = []

    def go(i: int) -> None:
        barrier.wait()
        results.append(latch.trip(f"cause {i}"))

    threads = [threading.Thread(target=go, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results.count(True) == 1 and len(stops) == 1
    assert len(latch.history) == 1


def test_latch_stays_set_until_a_named_operator_clears_it():
    cleared: list[tuple[str, str]] = []
    latch = StopLatch(lambda: None, on_clear=lambda who, trip: cleared.append((who, trip.cause)))
    latch.trip("stale wrench stream", "quiet")
    assert latch.wait(0.01)
    with pytest.raises(ValueError, match="operator"):
        latch.clear("  ")
    assert latch.is_set()
    assert latch.clear("alice").cause == "stale wrench stream"
    assert not latch.is_set() and cleared == [("alice", "stale wrench stream")]
    assert latch.trip("operator", "again") is True


def test_failing_stop_is_named_in_the_trip_and_a_failing_recorder_does_not_undo_it():
    def boom() -> None:
        raise ConnectionError("socket gone")

    def bad_record(trip: safety.Trip) -> None:
        raise RuntimeError("disk full")

    latch = StopLatch(boom, bad_record)
    latch.trip("force limit", "over")
    assert isinstance(latch.stop_error, ConnectionError)
    assert "stop_now failed: socket gone" in latch.tripped.detail
    assert latch.is_set()
    assert isinstance(latch.callback_errors[0], RuntimeError)


def test_force_monitor_trips_on_the_first_record_over_the_limit_naming_its_ft_sequence():
    stops: list[int] = []
    latch = StopLatch(lambda: stops.append(1))
    seen: list[float] = []
    mon = ForceLimitMonitor(latch, 1.0, _chain(), downstream=lambda s, w, t, f: seen.append(f))
    for i, fz in enumerate([0.2, 0.9, 0.99, 1.01, 1.5, 2.0]):
        mon(_sample(i, fz))
    assert stops == [1]
    assert "ft_sequence 1003" in latch.tripped.detail and "1.0100" in latch.tripped.detail
    assert latch.cause == safety.FORCE_LIMIT
    assert mon.over_limit == 3 and mon.peak_n == pytest.approx(2.0)
    assert seen == pytest.approx([0.2, 0.9, 0.99, 1.01, 1.5, 2.0])  # downstream sees every record


def test_force_monitor_removes_bias_and_gravity_before_comparing():
    latch = StopLatch(lambda: None)
    chain = _chain(mass_kg=0.05)  # 0.49 N of tool weight along sensor z when untilted
    g = chain.gravity_wrench((0.0, 0.0, 0.0))
    assert g[2] == pytest.approx(-0.05 * 9.80665)
    offset = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 0.0])
    chain.set_tare([offset + g] * 10, (0.0, 0.0, 0.0))
    chain.set_pose((0.0, 0.0, 0.0))
    mon = ForceLimitMonitor(latch, 1.0, chain)
    mon(_sample(1, 3.0 + g[2] + 0.8))  # bias + gravity + 0.8 N contact
    assert not latch.is_set() and mon.peak_n == pytest.approx(0.8)
    mon(_sample(2, 3.0 + g[2] + 1.2))
    assert latch.is_set() and "1.2000" in latch.tripped.detail


def test_force_monitor_downstream_gets_copies_it_may_keep():
    kept: list[np.ndarray] = []
    mon = ForceLimitMonitor(
        StopLatch(lambda: None), 5.0, _chain(), lambda s, w, t, f: kept.append(t)
    )
    mon(_sample(1, 0.5))
    mon(_sample(2, 0.7))
    assert [k[2] for k in kept] == pytest.approx([0.5, 0.7])


def test_force_monitor_uses_the_tip_transform_magnitude():
    latch = StopLatch(lambda: None)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    mon = ForceLimitMonitor(latch, 1.0, _chain(rotation=rot))
    s = _sample(1, 0.0)
    s.wrench = (0.6, 0.6, 0.6, 0.0, 0.0, 0.0)  # |F| = 1.039 N whatever the rotation
    mon(s)
    assert latch.is_set()


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # inf * 0
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_force_monitor_trips_on_a_non_finite_force(bad):
    """NaN compares false with everything: `f > limit` alone would pass it for ever."""
    latch = StopLatch(lambda: None)
    mon = ForceLimitMonitor(latch, 1.0, _chain())
    mon(_sample(1, 0.2))
    assert not latch.is_set()
    mon(_sample(2, bad))
    assert latch.cause == safety.FORCE_LIMIT
    assert "non-finite" in latch.tripped.detail and "ft_sequence 1002" in latch.tripped.detail
    assert mon.non_finite == 1 and mon.over_limit == 1


def test_force_monitor_trips_when_a_record_cannot_be_checked():
    latch = StopLatch(lambda: None)
    mon = ForceLimitMonitor(latch, 1.0, _chain())
    s = _sample(1, 0.0)
    s.wrench = (0.0, 0.0)  # not six values: the chain raises, the force is unknown
    mon(s)
    assert latch.cause == safety.FORCE_LIMIT and "force check failed" in latch.tripped.detail
    assert mon.errors == 1 and mon.processed == 1


def test_a_stream_fault_stop_from_the_sensor_trips_the_latch():
    latch = StopLatch(lambda: None)
    mon = ForceLimitMonitor(latch, 1.0, _chain())
    mon.on_stream_fault({"kind": "sequence", "stop": False, "detail": "one bogus record"})
    assert not latch.is_set() and mon.stream_faults == 1
    mon.on_stream_fault({"kind": "sequence", "stop": True, "detail": "3 faults", "t_ns": 7})
    assert latch.tripped == safety.Trip(7, safety.WRENCH_FAULT, "3 faults")
    assert latch.status == "stopped: wrench stream fault"


def test_force_monitor_refuses_a_non_positive_limit():
    with pytest.raises(ValueError, match="force limit = 0"):
        ForceLimitMonitor(StopLatch(lambda: None), 0, _chain())


def test_watchdog_trips_when_an_armed_stream_goes_quiet():
    latch = StopLatch(lambda: None)
    dog = Watchdog(latch)
    feed = dog.watch("wrench", safety.STALE_WRENCH, period_s=0.002, periods=25)  # 50 ms
    dog.arm()
    t0 = 1_000_000_000
    for k in range(0, 101, 5):
        dog.check(t0 - 100_000_000 + k * 1_000_000)  # never fed since arm(): not judged
    assert not latch.is_set()
    feed(t0)
    for k in range(0, 50, 5):
        dog.check(t0 + k * 1_000_000)
    dog.check(t0 + 49_000_000)
    assert not latch.is_set()
    dog.check(t0 + 51_000_000)
    assert latch.cause == safety.STALE_WRENCH and "no wrench for 51.0 ms" in latch.tripped.detail


def test_watchdog_judges_a_stream_seen_before_arm_from_the_arm_time():
    """A stream that streamed before arm() and goes quiet right then still trips: the session
    arms after the first records, and nothing accepted afterwards must mean a stop."""
    latch = StopLatch(lambda: None)
    dog = Watchdog(latch)
    feed = dog.watch("wrench", safety.STALE_WRENCH, period_s=0.002, periods=25)  # 50 ms
    feed(time.monotonic_ns() - 5_000_000)
    dog.arm()  # and never fed again
    t = time.monotonic_ns()
    for k in range(1, 10):
        dog.check(t + k * 5_000_000)  # up to 45 ms after arm
    assert not latch.is_set()
    dog.check(t + 55_000_000)
    assert latch.cause == safety.STALE_WRENCH and "no wrench for" in latch.tripped.detail


def test_watchdog_thread_trips_a_real_stall_and_stops_cleanly():
    latch = StopLatch(lambda: None)
    with Watchdog(latch, tick_s=0.002) as dog:
        feed = dog.watch("volume", safety.STALE_VOLUME, period_s=1 / 60, periods=2)
        dog.arm("volume")
        for _ in range(10):
            feed()
            time.sleep(0.01)
        assert not latch.is_set()
        assert latch.wait(1.0)
    assert latch.cause == safety.STALE_VOLUME
    assert not any(t.name == "watchdog" for t in threading.enumerate())


def test_watchdog_does_not_blame_a_stream_for_its_own_stall():
    latch = StopLatch(lambda: None)
    dog = Watchdog(latch, tick_s=0.005)  # a tick later than 20 ms means this process stalled
    feed = dog.watch("wrench", safety.STALE_WRENCH, period_s=0.002, periods=25)  # 50 ms
    dog.arm()
    t0 = 10**9
    feed(t0)
    dog.check(t0 + 5_000_000)
    dog.check(t0 + 80_000_000)  # 75 ms since the last tick: our stall, not the stream's
    assert not latch.is_set() and dog.own_stalls == 1
    for k in range(1, 10):  # ticking normally again; 45 ms after the stall ended: not yet
        dog.check(t0 + 80_000_000 + k * 5_000_000)
    assert not latch.is_set()
    dog.check(t0 + 131_000_000)  # 51 ms of silence while listening
    assert latch.cause == safety.STALE_WRENCH


def test_disarmed_watchdog_ignores_a_quiet_stream():
    latch = StopLatch(lambda: None)
    dog = Watchdog(latch)
    feed = dog.watch("wrench", safety.STALE_WRENCH, 0.002, 5)
    dog.arm()
    feed(0)
    dog.disarm("wrench")
    for k in range(1, 200):
        dog.check(k * 5_000_000)
    assert not latch.is_set()


def test_estimate_monitor_trips_on_estimated_and_predicted_force_naming_the_frame():
    latch = StopLatch(lambda: None)
    mon = EstimateMonitor(latch, estimate_limit_n=1.0, predict_limit_n=0.8)
    mon.on_estimate({"force": 0.9, "horizon": 0, "frame_index": 10})
    assert not latch.is_set()
    mon.on_estimate({"force": 0.9, "horizon": 2, "frame_index": 11, "model": "resnet4d"})
    assert latch.cause == safety.PREDICT_LIMIT and "frame_index 11" in latch.tripped.detail
    latch.clear("op")
    mon.on_estimate({"force": 1.2, "horizon": 0, "frame_index": 12})
    assert latch.cause == safety.ESTIMATE_LIMIT


def test_disabled_estimate_monitor_counts_but_never_trips():
    latch = StopLatch(lambda: None)
    mon = EstimateMonitor(latch, 1.0, 1.0, enabled=False)
    mon.on_estimate({"force": 5.0, "horizon": 0, "frame_index": 1})
    assert mon.over_limit == 1 and not latch.is_set()


def test_stale_estimate_stream_trips_through_the_watchdog():
    latch = StopLatch(lambda: None)
    dog = Watchdog(latch)
    mon = EstimateMonitor(latch, 1.0, 1.0, watchdog=dog, period_s=0.01, stale_periods=3)
    mon.on_estimate({"force": 0.1, "horizon": 0, "frame_index": 1})
    now = time.monotonic_ns()
    for k in range(0, 45, 5):
        dog.check(now + k * 1_000_000)
    assert latch.cause == safety.STALE_ESTIMATE


# --- on the mock rig ------------------------------------------------------------------------


@pytest.mark.mock_rig(overrides=LIGHT_OCT)
def test_force_limit_stop_on_the_child_rig_stops_the_hexapod_and_records_why(child_rig, tmp_path):
    s = run_session(
        child_rig, tmp_path / "f", duration_s=8.0,
        overrides=merged(FAST, PATIENT, {"safety": {"force_limit_n": 0.25}}),
    )  # fmt: skip
    r = s.results[0]
    assert r.status == "stopped: force limit" and s.latch.is_set()
    assert s.failure is None
    p0 = child_rig.hexapod.pose_at(time.monotonic_ns())
    time.sleep(0.3)
    assert np.allclose(child_rig.hexapod.pose_at(time.monotonic_ns()), p0)  # it stays stopped
    seq = int(r.trip.detail.split("ft_sequence ")[1].split()[0])
    with open_experiment(r.path) as e:
        assert e.status == "stopped: force limit"
        stops = [(t, d) for t, k, d in e.events if k == "stop"]
        assert len(stops) == 1 and f"ft_sequence {seq}" in stops[0][1]
        i = np.flatnonzero(e["force/ft_sequence"] == seq)[0]
        tip = np.linalg.norm(e["force/tip"], axis=1)
        assert tip[i] > 0.25 and np.all(tip[:i] <= 0.25)  # the first record over the limit
    child_rig.truth.flush()
    truth = open_truth(child_rig.truth_path)
    cmds, t_cmd = truth["hexapod/command"], truth["hexapod/t_recv_ns"]
    k = np.flatnonzero(truth["netft/ft_sequence"] == seq)[0]
    t_sent = truth["netft/t_send_ns"][k]
    stop_at = t_cmd[(cmds == "#24") & (t_cmd >= t_sent)]
    assert len(stop_at) >= 1  # the immediate stop reached the controller after that record
    after = cmds[t_cmd > stop_at[0]]
    assert not any(c.startswith("MOV") for c in after)  # and nothing moved it again


@pytest.mark.mock_rig(overrides=LIGHT_OCT)
def test_stale_wrench_stream_on_the_child_rig_trips_the_watchdog(child_rig, tmp_path):
    s = run_session(
        child_rig, tmp_path / "w", duration_s=6.0, overrides=merged(FAST, NO_LIMIT),
        on_start=lambda sess, plan: later(1.0, lambda: child_rig.netft.set_faults(stall_ms=400)),
    )  # fmt: skip
    r = s.results[0]
    assert r.status == "stopped: stale wrench stream", r.status
    assert "no wrench for" in r.trip.detail
    with open_experiment(r.path) as e:
        assert e.status == r.status
        assert any(k == "stop" and "stale wrench stream" in d for _, k, d in e.events)
    child_rig.truth.flush()


def test_wait_settled_returns_once_the_trip_is_stopped_and_recorded():
    recorded = threading.Event()
    latch = StopLatch(lambda: time.sleep(0.05), lambda trip: recorded.set())
    assert not latch.wait_settled(0.0)
    t = threading.Thread(target=latch.trip, args=("force limit", "x"))
    t.start()
    assert latch.wait(1.0)  # set at once, before the (slow) stop has returned
    assert latch.wait_settled(1.0) and recorded.is_set()
    t.join()
    latch.clear("op")
    assert not latch.wait_settled(0.0)


@pytest.mark.mock_rig(overrides=LIGHT_OCT)
def test_a_stop_event_on_the_bus_is_an_operator_stop(child_rig, tmp_path):
    from rig import bus

    with bus.Publisher("tcp://127.0.0.1:0") as panel:
        s = run_session(
            child_rig, tmp_path / "o", duration_s=6.0,
            overrides=merged(
                FAST, NO_LIMIT, PATIENT, {"bus": {"estimate_endpoint": panel.endpoint}}
            ),
            on_start=lambda sess, plan: later(
                1.0, lambda: panel.publish("event", bus.event_header("stop", "panel button"))
            ),
            listen_bus=True,
        )  # fmt: skip
    r = s.results[0]
    assert r.status == "stopped: operator" and "panel button" in r.trip.detail
    with open_experiment(r.path) as e:
        assert any(k == "stop" and "operator" in d for _, k, d in e.events)


def test_watchdog_trips_a_quiet_stream_even_when_every_tick_comes_late():
    latch = StopLatch(lambda: None)
    dog = Watchdog(latch, tick_s=0.005)  # a tick later than 20 ms counts as our own stall
    feed = dog.watch("wrench", safety.STALE_WRENCH, period_s=0.002, periods=25)  # 50 ms
    dog.arm()
    t0 = 10**9
    feed(t0)
    dog.check(t0)
    now = t0
    while not latch.is_set() and now < t0 + 10**9:  # every tick 25 ms late, for up to 1 s
        now += 25_000_000
        dog.check(now)
    assert latch.cause == safety.STALE_WRENCH
    assert dog.own_stalls >= 2
    assert now - t0 <= 2 * 100_000_000 + 50_000_000  # grace once per 2x timeout, then the limit

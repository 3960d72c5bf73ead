"""The estimate service loop: keeps up at 60 Hz, estimates the newest window when behind, and
counts what it skipped, with no unbounded queue.

`WindowMeanTestEstimator` is a test double for the loop only (the real streaming estimator is
tested with the model zoo): its "force" is the mean of the first voxel of each volume in its
window, and the volumes carry their frame index there, so each estimate names its exact window.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time
from collections import deque

import numpy as np
import pytest

from rig import bus
from rig.bus import Publisher, Subscriber
from rig.serve import EstimateService

_inproc = itertools.count()


class WindowMeanTestEstimator:
    model_name = "window-mean-test"
    horizon = 0

    def __init__(self, history: int = 5, delay_s: float = 0.0):
        self.history = history
        self.delay_s = delay_s
        self.window: deque[tuple[int, float]] = deque(maxlen=history)

    def push(self, data: np.ndarray, frame_index: int, t_ns: int) -> None:
        self.window.append((frame_index, float(data.flat[0])))

    def ready(self) -> bool:
        return len(self.window) == self.history

    def estimate(self) -> float:
        if self.delay_s:
            time.sleep(self.delay_s)
        return float(np.mean([v for _, v in self.window]))


def volume(i: int, shape=(32, 32, 430)) -> np.ndarray:
    v = np.zeros(shape, np.uint16)
    v.flat[0] = i
    return v


def feed(pub: Publisher, n: int, rate_hz: float, shape=(32, 32, 430)) -> threading.Thread:
    def run():
        t0 = time.monotonic()
        for i in range(n):
            delay = t0 + i / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.publish("volume", bus.volume_header(i, time.monotonic_ns()), volume(i, shape))

    th = threading.Thread(target=run, name="test-volume-feed")
    th.start()
    return th


def collect(sub: Subscriber, until) -> list[dict]:
    out = []
    while not until():
        msg = sub.recv(50)
        if msg is not None:
            out.append(msg.header)
    while (msg := sub.recv(200)) is not None:
        out.append(msg.header)
    return out


@pytest.fixture
def rig_bus():
    vol_pub = Publisher("tcp://127.0.0.1:0")
    closers = [vol_pub.close]
    yield vol_pub, closers
    for close in reversed(closers):
        close()


def start_service(vol_pub, closers, estimator, **kw):
    svc = EstimateService(
        estimator, vol_pub.endpoint, "tcp://127.0.0.1:0", status_interval_s=0, **kw
    )
    closers.append(svc.close)
    est_sub = Subscriber(svc.pub.endpoint, ["estimate"])
    closers.append(est_sub.close)
    bus.connect(vol_pub, svc.sub)
    bus.connect(svc.pub, est_sub)
    svc.start()
    return svc, est_sub


def check_windows(estimates: list[dict], history: int) -> None:
    """Each estimate is the mean of the `history` frames ending at its frame index."""
    for e in estimates:
        fi = e["frame_index"]
        assert e["force"] == pytest.approx(np.mean(range(fi - history + 1, fi + 1))), e


def test_service_keeps_up_with_60_hz_volumes_and_estimates_each_one(rig_bus):
    vol_pub, closers = rig_bus
    est = WindowMeanTestEstimator(history=5)
    svc, est_sub = start_service(vol_pub, closers, est)
    n = 120
    feeder = feed(vol_pub, n, 60.0)
    estimates = collect(est_sub, lambda: not feeder.is_alive() and svc.volumes >= n)
    feeder.join()
    expected = n - (est.history - 1)
    # tolerant of a scheduling hiccup on a shared 2-core machine, exact in the accounting
    assert len(estimates) >= 0.95 * expected
    assert svc.warmup + svc.seq + svc.skipped + svc.sub.gaps.get("volume", 0) == n
    assert svc.skipped <= 0.05 * n
    assert [e["seq"] for e in estimates] == list(range(len(estimates)))
    assert estimates[-1]["frame_index"] == n - 1
    check_windows(estimates, est.history)
    for e in estimates:
        assert e["model"] == "window-mean-test" and e["horizon"] == 0
        assert e["latency_ns"] > 0 and e["t_pub_ns"] - e["latency_ns"] > 0


def test_slowed_service_estimates_the_newest_window_and_counts_skips_exactly(rig_bus):
    vol_pub, closers = rig_bus
    est = WindowMeanTestEstimator(history=4, delay_s=0.04)  # 25 Hz against 60 Hz volumes
    svc, est_sub = start_service(vol_pub, closers, est, rcvhwm=1000)
    n = 90
    feeder = feed(vol_pub, n, 60.0)
    estimates = collect(est_sub, lambda: not feeder.is_alive() and svc.volumes >= n)
    feeder.join()
    assert svc.sub.gaps.get("volume", 0) == 0  # the queue is large enough here: no drops
    skipped = [e["skipped"] for e in estimates]
    assert sum(skipped) == svc.skipped > 0
    assert svc.warmup == est.history - 1
    assert svc.warmup + len(estimates) + sum(skipped) == n
    # between two estimates, exactly the skipped volumes went by
    for a, b in itertools.pairwise(estimates):
        assert b["frame_index"] - a["frame_index"] == b["skipped"] + 1
    assert estimates[-1]["frame_index"] == n - 1  # caught up with the newest volume
    check_windows(estimates, est.history)  # each window is the newest `history` volumes
    assert svc.max_batch > 1


def test_a_service_slower_than_its_volumes_drains_the_backlog_in_flight_and_lags_one_estimate():
    """Behind the service's RCVHWM (8) more volumes wait in ZeroMQ: the publisher's queue (1000
    here, the old default) and the TCP buffers. A drain that stopped at the empty RCVHWM queue
    took a few per estimate and the backlog grew to seconds (8 s measured at 3 estimates/s);
    each drain now takes what is in flight, so a volume waits about one estimate at most."""
    vol_pub = Publisher("tcp://127.0.0.1:0", hwm=1000)
    closers = [vol_pub.close]
    try:
        est = WindowMeanTestEstimator(history=4, delay_s=0.3)  # ~3 estimates/s, 60 volumes/s
        svc, est_sub = start_service(vol_pub, closers, est)
        n = 360
        feeder = feed(vol_pub, n, 60.0)
        estimates = collect(
            est_sub,
            lambda: not feeder.is_alive() and svc.volumes + svc.sub.gaps.get("volume", 0) >= n,
        )
        feeder.join()
        while (msg := est_sub.recv(1000)) is not None:  # the estimate under way at the end
            estimates.append(msg.header)
    finally:
        for close in reversed(closers):
            close()
    assert len(estimates) >= 10
    ages = [e["latency_ns"] / 1e9 for e in estimates[2:]]  # after the window first filled
    # one estimate (0.3 s) plus the volume's wait for the drain: well under 3 estimates' time
    assert max(ages) < 3 * est.delay_s, ages
    assert estimates[-1]["frame_index"] == n - 1  # and it caught up with the newest volume
    assert svc.warmup + svc.seq + svc.skipped + svc.sub.gaps.get("volume", 0) == n


def test_service_queue_stays_bounded_when_far_behind():
    ep = f"inproc://serve-bounded-{next(_inproc)}"
    vol_pub = Publisher(ep, hwm=4)
    est = WindowMeanTestEstimator(history=2, delay_s=0.1)
    svc = EstimateService(
        est,
        Subscriber(ep, ["volume"], hwm=4),
        f"inproc://serve-out-{next(_inproc)}",
        status_interval_s=0,
    )
    try:
        bus.connect(vol_pub, svc.sub)
        svc.start()
        n = 300
        shape = (4, 4, 4)
        for i in range(n):  # a burst far faster than 10 estimates per second
            vol_pub.publish("volume", bus.volume_header(i, time.monotonic_ns()), volume(i, shape))
        deadline = time.monotonic() + 10
        seen = -1
        while svc.volumes != seen:  # until it has taken everything still queued
            assert time.monotonic() < deadline, svc.stats()
            seen = svc.volumes
            time.sleep(0.4)
        vol_pub.publish("volume", bus.volume_header(n, time.monotonic_ns()), volume(n, shape))
        while svc.seq == 0 or svc.volumes + svc.sub.gaps.get("volume", 0) < n + 1:
            assert time.monotonic() < deadline, svc.stats()
            time.sleep(0.02)
    finally:
        svc.close()
        svc.sub.close()
        vol_pub.close()
    gaps = svc.sub.gaps.get("volume", 0)
    assert gaps > 0  # ZeroMQ dropped at the high-water marks instead of queueing
    # send HWM + receive HWM (+ the one in hand), a few times over: the burst's publisher
    # refills the freed slots while a drain is under way (seen at 11 on a loaded machine)
    assert svc.max_batch <= 3 * (4 + 4 + 1)
    assert svc.warmup + svc.seq + svc.skipped + gaps == n + 1


def test_service_refuses_an_object_missing_the_estimator_protocol():
    class NoWindow:
        model_name = "x"
        horizon = 0

        def push(self, *a): ...

        def ready(self): ...

        def estimate(self): ...

    with pytest.raises(TypeError, match="'history'"):
        EstimateService(NoWindow(), "inproc://a", "inproc://b")


def test_status_line_reports_rates_skips_and_latency_percentiles(rig_bus):
    vol_pub, closers = rig_bus
    lines: list[str] = []
    est = WindowMeanTestEstimator(history=2)
    svc = EstimateService(
        est, vol_pub.endpoint, "tcp://127.0.0.1:0", status_interval_s=0.3, log=lines.append
    )
    closers.append(svc.close)
    bus.connect(vol_pub, svc.sub)
    svc.start()
    feeder = feed(vol_pub, 40, 60.0, shape=(4, 4, 4))
    feeder.join()
    deadline = time.monotonic() + 5
    while not any("latency p50" in ln for ln in lines) and time.monotonic() < deadline:
        time.sleep(0.05)
    line = next(ln for ln in lines if "latency p50" in ln)
    assert "window-mean-test" in line and "volumes" in line and "Hz" in line
    assert "p99" in line and "skipped" in line and "gaps" in line


def test_rig_serve_fails_with_a_clear_message_when_the_estimator_is_missing(
    tmp_path, monkeypatch, capsys
):
    from rig.cli import main

    ckpt = tmp_path / "ckpt.pt"
    ckpt.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "inference.runtime", None)  # import fails
    assert main(["serve", "--checkpoint", str(ckpt)]) == 2
    err = capsys.readouterr().err
    assert "streaming estimator is not available" in err and "inference.runtime" in err


def test_rig_serve_refuses_a_missing_checkpoint_naming_it(tmp_path, capsys):
    from rig.cli import main

    missing = tmp_path / "nope.pt"
    assert main(["serve", "--checkpoint", str(missing)]) == 3  # rig.cli: bad file or path
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file" in err and err.count("\n") == 1


class PickyTestEstimator(WindowMeanTestEstimator):
    """Raises in push on a volume whose first voxel is 1000, returns NaN for 2000 (input that
    passes the bus but not the model); reset() forgets the window, as the real one does."""

    resets = 0

    def push(self, data, frame_index, t_ns):
        if data.flat[0] == 1000:
            raise RuntimeError("cannot preprocess this volume")
        super().push(data, frame_index, t_ns)

    def estimate(self):
        return float("nan") if self.window[-1][1] == 2000 else super().estimate()

    def reset(self):
        self.resets += 1
        self.window.clear()


def test_volumes_the_estimator_refuses_are_counted_and_the_service_goes_on(rig_bus):
    vol_pub, closers = rig_bus
    est = PickyTestEstimator(history=1)
    lines: list[str] = []
    svc = EstimateService(est, vol_pub.endpoint, "tcp://127.0.0.1:0", status_interval_s=0,
                          log=lines.append)  # fmt: skip
    closers.append(svc.close)
    est_sub = Subscriber(svc.pub.endpoint, ["estimate"])
    closers.append(est_sub.close)
    bus.connect(vol_pub, svc.sub)
    bus.connect(svc.pub, est_sub)
    svc.start()
    values = [1, 1000, 2, 2000, 3]
    deadline = time.monotonic() + 10
    for i, v in enumerate(values):
        vol_pub.publish("volume", bus.volume_header(i, time.monotonic_ns()), volume(v, (4, 4, 4)))
        # one at a time: a service that lags would drain two and push only the newest
        while svc.volumes <= i and time.monotonic() < deadline:
            time.sleep(0.005)
    got = collect(est_sub, lambda: svc.volumes >= len(values) or time.monotonic() > deadline)
    assert [e["force"] for e in got] == [1.0, 2.0, 3.0]  # no NaN was ever published
    assert svc.error is None and svc._thread.is_alive()
    assert svc.rejects == {"estimator": 2} and est.resets == 2
    assert svc.stats()["rejected"] == {"estimator": 2}
    assert any("estimator refused it (RuntimeError: cannot preprocess" in ln for ln in lines)
    assert svc.seq + svc.skipped + svc.warmup + svc.refused == len(values)


class ResettableWindowMeanTestEstimator(WindowMeanTestEstimator):
    def reset(self) -> None:
        self.window.clear()


def test_a_new_experiment_in_the_volume_headers_resets_the_window_before_it(rig_bus):
    """No window (or recurrent state) carries over from one experiment to the next."""
    vol_pub, closers = rig_bus
    est = ResettableWindowMeanTestEstimator(history=3)
    svc, est_sub = start_service(vol_pub, closers, est)
    plan = [None] * 5 + [0] * 10 + [None] * 5 + [1] * 10  # between, exp 0, between, exp 1
    for i, experiment in enumerate(plan):
        vol_pub.publish("volume", bus.volume_header(i, time.monotonic_ns(), experiment), volume(i))
        time.sleep(1 / 60)
    estimates = collect(est_sub, lambda: svc.volumes >= len(plan))
    assert svc.experiment_resets == 3 and svc.stats()["experiment_resets"] == 3
    for e in estimates:  # every window lies inside one stretch of the plan
        fi = e["frame_index"]
        assert len(set(plan[fi - 2 : fi + 1])) == 1, fi
    # the warm-up after each change: at least 2 volumes of each of the 4 stretches unestimated
    assert svc.warmup >= 4 * (est.history - 1)
    assert svc.warmup + svc.seq + svc.skipped + svc.sub.gaps.get("volume", 0) == len(plan)


def test_volume_headers_refuse_an_experiment_that_is_not_a_non_negative_integer():
    from rig.messages import MalformedMessage, _check_fields

    _check_fields("volume", {"t_ns": 1, "frame_index": 0, "experiment": 2})
    for bad in (-1, "2", 1.5, True):
        with pytest.raises(MalformedMessage, match="experiment"):
            _check_fields("volume", {"t_ns": 1, "frame_index": 0, "experiment": bad})

"""Needle trajectories: shapes, refusal of what breaks a limit, and the drift-free executor."""

import math
import threading
import time

import numpy as np
import pytest

from drivers.hexapod import Hexapod
from mocks.hexapod import HexapodMock
from rig import config
from rig.trajectory import Executor, Limits, TrajectoryError, sine, spline, validate

AXIS = (0.0, 0.0, -1.0)
START = (0.0, 0.0, -5.0, 0.0, 0.0, 0.0)
LIMITS = Limits((-20.0,) * 6, (20.0,) * 6, max_velocity=10.0, max_acceleration=500.0)


def test_sine_moves_along_the_needle_axis_at_the_command_rate():
    tr = sine(START, AXIS, amplitude_mm=1.0, freq_hz=0.5, duration_s=2.0, rate_hz=100.0)
    assert len(tr.t_s) == 201 and tr.t_s[1] == pytest.approx(0.01)
    depth = np.sin(2 * np.pi * 0.5 * tr.t_s)
    assert tr.poses[:, 2] == pytest.approx(-5.0 - depth)
    assert (tr.poses[:, [0, 1, 3, 4, 5]] == 0).all()
    validate(tr, LIMITS)


def test_spline_is_seeded_within_depth_range_and_starts_at_d0():
    kw = dict(d0_mm=1.0, dmax_mm=3.0, knot_s=1.0, duration_s=5.0, rate_hz=100.0)
    a = spline(START, (0.6, 0.0, -0.8), seed=3, **kw)
    b = spline(START, (0.6, 0.0, -0.8), seed=3, **kw)
    c = spline(START, (0.6, 0.0, -0.8), seed=4, **kw)
    assert np.array_equal(a.poses, b.poses) and not np.array_equal(a.poses, c.poses)
    depth = (a.poses[:, 0] - START[0]) / 0.6
    assert depth[0] == pytest.approx(1.0)
    assert depth.min() >= 1.0 - 1e-9 and depth.max() <= 3.0 + 1e-9
    knots = a.params["knots_mm"]
    assert depth[100::100] == pytest.approx(knots[1:6], abs=1e-9)
    validate(a, LIMITS)


def test_workspace_violation_names_the_first_sample_axis_value_and_limit():
    start = (0.0, 0.0, -19.5, 0.0, 0.0, 0.0)
    tr = sine(start, AXIS, amplitude_mm=1.0, freq_hz=0.2, duration_s=3.0, rate_hz=50.0)
    first = int(np.argmax(tr.poses[:, 2] < -20.0))
    with pytest.raises(TrajectoryError) as e:
        validate(tr, LIMITS)
    err = e.value
    assert (err.axis, err.limit) == ("Z", -20.0)
    assert err.t_s == pytest.approx(tr.t_s[first]) and err.value == tr.poses[first, 2]
    assert "Z" in str(err) and "-20" in str(err) and f"{tr.t_s[first]:.4f}" in str(err)


def test_velocity_violation_is_refused_at_the_first_interval():
    # peak speed A * 2 pi f = 12.6 mm/s at t = 0 > 10 mm/s
    tr = sine(START, AXIS, amplitude_mm=2.0, freq_hz=1.0, duration_s=1.0, rate_hz=100.0)
    with pytest.raises(TrajectoryError, match="velocity") as e:
        validate(tr, LIMITS)
    assert (e.value.axis, e.value.limit, e.value.t_s) == ("Z", 10.0, pytest.approx(0.01))
    assert abs(e.value.value) == pytest.approx(4 * np.pi, rel=0.01)


def test_acceleration_violation_is_refused_where_it_first_exceeds():
    # |a| = A w^2 sin(w t) crosses 5 mm/s^2 at w t = asin(5 / (A w^2)); speed stays legal
    w = 2 * np.pi * 0.5
    tr = sine(START, AXIS, amplitude_mm=1.0, freq_hz=0.5, duration_s=2.0, rate_hz=100.0)
    limits = Limits((-20.0,) * 6, (20.0,) * 6, max_velocity=10.0, max_acceleration=5.0)
    with pytest.raises(TrajectoryError, match="acceleration") as e:
        validate(tr, limits)
    assert e.value.axis == "Z" and e.value.limit == 5.0
    assert e.value.t_s == pytest.approx(math.asin(5.0 / w**2) / w, abs=0.011)


def test_non_finite_poses_are_refused():
    tr = sine(START, AXIS, amplitude_mm=1.0, freq_hz=0.5, duration_s=1.0, rate_hz=10.0)
    tr.poses[4, 1] = np.nan
    with pytest.raises(TrajectoryError, match="non-finite") as e:
        validate(tr, LIMITS)
    assert (e.value.axis, e.value.t_s) == ("Y", pytest.approx(0.4))


def test_limits_come_from_the_config():
    lim = Limits.from_config(config.load().hexapod)
    assert lim.max_velocity == 10.0 and lim.workspace_min[0] == -20.0


@pytest.fixture
def mock_and_hexapod():
    m = HexapodMock(serial=False, reference_time_s=0.05)
    m.start()
    hx = Hexapod(
        f"tcp://127.0.0.1:{m.port}",
        workspace_min=[-20.0] * 6,
        workspace_max=[20.0] * 6,
        read_timeout_s=1.0,
    )
    hx.connect()
    hx.reference(5)
    hx.servo(True)
    yield m, hx
    hx.close()
    m.close()


def _movs(mock, after_ns=0):
    return [(t, c) for t, c in mock.command_log if c.startswith("MOV ") and t >= after_ns]


def test_executor_keeps_its_rate_without_drift_over_10_s(mock_and_hexapod):
    mock, hx = mock_and_hexapod
    rate = 100.0
    tr = sine(START, AXIS, amplitude_mm=1.0, freq_hz=0.5, duration_s=10.0, rate_hz=rate)
    trace = Executor(hx, tr, pose_rate_hz=25.0).run()
    assert trace.status == "complete", trace.status
    assert len(trace.commanded_t_ns) == len(tr.t_s) == 1001
    streamed = _movs(mock, trace.t0_ns)
    assert len(streamed) == 1001
    # no command before its deadline, and the last one on time: lateness does not accumulate
    deadlines = trace.t0_ns + np.arange(1001) * int(1e9 / rate)
    assert (trace.commanded_t_ns >= deadlines).all()
    last_late_s = (streamed[-1][0] - deadlines[-1]) / 1e9
    assert 0 <= last_late_s < 0.1, last_late_s
    span_s = (streamed[-1][0] - streamed[0][0]) / 1e9
    assert span_s == pytest.approx(10.0, abs=0.1)
    # poses sampled at a quarter of the command rate and following the commands
    assert len(trace.measured_t_ns) == pytest.approx(251, abs=1)
    assert np.abs(trace.measured[:, 2] - (-5.0)).max() == pytest.approx(1.0, abs=0.1)


def test_executor_stops_before_the_next_command_when_the_latch_trips(mock_and_hexapod):
    mock, hx = mock_and_hexapod
    tr = sine(START, AXIS, amplitude_mm=1.0, freq_hz=0.5, duration_s=10.0, rate_hz=100.0)
    stop = threading.Event()
    tripped = []

    def trip():
        tripped.append(time.monotonic_ns())
        stop.set()

    timer = threading.Timer(1.0, trip)  # the approach to the start pose takes 0.5 s
    timer.start()
    trace = Executor(hx, tr, stop=stop).run()
    timer.join()
    assert trace.status.startswith("stopped")
    assert 0 < len(trace.commanded_t_ns) < 1001
    time.sleep(0.05)
    # at most the command already past its check when the latch tripped, then nothing
    assert len(_movs(mock, tripped[0])) <= 1
    assert trace.commanded_t_ns[-1] <= tripped[0]
    assert len(_movs(mock, trace.t0_ns)) == len(trace.commanded_t_ns)


class _TripBeforeMove:
    """The hexapod as a trip can race it: move number `at` has been decided (the executor read
    the latch clear), then another thread trips the latch and its #24 goes out, then the MOV is
    written."""

    def __init__(self, hexapod, latch, at: int):
        self.hexapod, self.latch, self.at, self.moves = hexapod, latch, at, 0

    def move(self, target) -> None:
        self.moves += 1
        if self.moves == self.at:
            t = threading.Thread(target=self.latch.trip, args=("signal", "SIGINT"))
            t.start()
            t.join(5.0)
            assert self.latch.wait_settled(5.0)
        self.hexapod.move(target)

    def __getattr__(self, name):
        return getattr(self.hexapod, name)


def _mov_after_stop(mock) -> list[str]:
    texts = [c for _, c in mock.command_log]
    first_stop = texts.index("#24")
    return [c for c in texts[first_stop:] if c.startswith(("MOV ", "MVR "))]


@pytest.mark.parametrize("gated", [True, False], ids=["gated", "ungated"])
def test_a_move_decided_before_a_trip_never_reaches_the_controller_after_its_24(
    mock_and_hexapod, gated
):
    """With the latch as the driver's motion gate (what rig.procedure wires), the MOV decided
    while the latch read clear is refused under the write lock #24 went out under; without the
    gate the same interleaving puts that MOV after #24 (the race a signal to a session once hit)."""
    from rig.safety import StopLatch

    mock, hx = mock_and_hexapod
    latch = StopLatch(hx.stop_now)
    if gated:
        hx.motion_gate = lambda: not latch.is_set()
    tr = sine(START, AXIS, amplitude_mm=1.0, freq_hz=0.5, duration_s=10.0, rate_hz=100.0)
    hx.move(START)
    assert wait_on_target(hx)
    racing = _TripBeforeMove(hx, latch, at=40)
    trace = Executor(racing, tr, stop=latch, approach=False).run()
    assert latch.is_set() and racing.moves == 40
    hx.error()  # a round trip: the controller has logged everything written before it
    late = _mov_after_stop(mock)
    if gated:
        assert late == [], late
        assert trace.status == "stopped: stop latch set"
        assert len(trace.commanded_t_ns) == 39  # the refused MOV is not in the trace
    else:
        assert len(late) == 1, late  # the race, reproduced: the gate is what closes it


def wait_on_target(hx, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(hx.on_target().values()):
            return True
        time.sleep(0.01)
    return False

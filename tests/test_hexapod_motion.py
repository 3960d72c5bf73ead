"""The hexapod mock's motion model: velocity-limited setpoint, servo lag, exact and causal poses."""

from __future__ import annotations

import numpy as np
import pytest

from mocks.hexapod.motion import MotionModel

MS = 1_000_000  # ns


def referenced(**kw) -> MotionModel:
    m = MotionModel(reference_time_s=0.0, **kw)
    m.start_reference(0)
    return m


def stream_sine(m: MotionModel, seconds: float, seed: int = 0):
    """MOV Z at 100 Hz with up to 2 ms of timing jitter, as an executor on a busy host does;
    returns platform and setpoint Z sampled every 0.25 ms."""
    f, amp = 0.5, 1.0
    m.set_velocity(1.25 * 2 * np.pi * f * amp)  # VLS just above the peak speed, as the session
    rng = np.random.default_rng(seed)
    n_cmd = int(seconds * 100)
    cmd_t = (np.arange(n_cmd) * 10 * MS + rng.uniform(0, 2 * MS, n_cmd)).astype(int)
    ts = np.arange(0, int(seconds * 1e9), MS // 4)
    z, s, k = [], [], 0
    for t in ts:
        while k < n_cmd and cmd_t[k] <= t:
            m.move(int(cmd_t[k]), {2: -amp * np.sin(2 * np.pi * f * (k + 1) * 0.01)})
            k += 1
        z.append(m.pose_at(int(t))[2])
        s.append(m.setpoint_at(int(t))[2])
    return ts, np.array(z), np.array(s)


def test_streamed_targets_give_a_smooth_motion_not_a_dash_and_a_stop():
    ts, z, s = stream_sine(referenced(), 2.0)
    dt = 0.25e-3
    v_pose, v_set = np.diff(z) / dt, np.diff(s) / dt
    mid = (ts > 0.85e9) & (ts < 1.15e9)  # around the sine's fastest part, well under way
    mid = mid[1:]
    # the setpoint dashes at VLS and waits; the platform behind the servo keeps moving
    assert (np.abs(v_set[mid]) < 1e-9).mean() > 0.1
    assert np.abs(v_pose[mid]).min() > 1.0
    # and its velocity changes by small steps (no velocity jumps)
    assert np.abs(np.diff(v_pose)).max() < 0.5
    # while it still follows the commanded line closely
    assert np.abs(z - s).max() < 0.05


def test_a_held_target_is_reached_exactly_one_servo_window_after_the_setpoint():
    m = referenced(velocity=10.0, servo_window_s=0.010)
    m.move(0, {0: 1.0})  # the setpoint arrives after 100 ms
    assert m.moving(105 * MS)[0] and not m.moving(105 * MS)[1]
    assert 0.9 < m.pose_at(105 * MS)[0] < 1.0
    assert not m.moving(110 * MS).any()
    assert m.pose_at(110 * MS)[0] == 1.0 and m.pose_at(500 * MS)[0] == 1.0
    # with no servo lag the platform is the setpoint
    m0 = referenced(velocity=10.0, servo_window_s=0.0)
    m0.move(0, {0: 1.0})
    assert m0.pose_at(50 * MS)[0] == pytest.approx(0.5)


def test_a_later_command_does_not_change_the_pose_at_earlier_times():
    m = referenced(velocity=10.0)
    m.move(0, {2: -2.0})
    before = [m.pose_at(t * MS).copy() for t in range(0, 40, 3)]
    m.move(40 * MS, {2: 1.0})  # retarget: the past stays as it was
    m.move(45 * MS, {0: 3.0})
    after = [m.pose_at(t * MS) for t in range(0, 40, 3)]
    assert all(np.array_equal(a, b) for a, b in zip(before, after, strict=True))
    assert m.pose_at(60 * MS)[0] > 0  # and the new commands act from their time on


def test_stop_holds_the_pose_from_the_stop_on():
    m = referenced(velocity=10.0)
    m.move(0, {0: 10.0})
    m.stop(50 * MS)
    p = m.pose_at(50 * MS)
    assert 0.3 < p[0] < 0.5
    assert np.array_equal(m.pose_at(51 * MS), p) and np.array_equal(m.pose_at(2_000 * MS), p)
    assert not m.moving(51 * MS).any() and np.array_equal(m.target(), p)


def test_reference_ends_exactly_at_home_and_unreferenced_until_then():
    m = MotionModel(reference_time_s=0.2, home=(1.0, 0, 0, 0, 0, 0))
    m.start_reference(0)
    assert m.busy(100 * MS) and not m.is_referenced(100 * MS) and m.moving(100 * MS).all()
    assert m.is_referenced(200 * MS) and not m.busy(200 * MS)
    assert np.array_equal(m.pose_at(200 * MS), [1.0, 0, 0, 0, 0, 0])

"""The guards that do not trust the force reading (rig.guards) and leased motion (rig.motion)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.guards import BiasStepCheck, DepthGuard, EstimateAgreement, IndentationCheck
from rig.motion import leased_move

GRAVITY_AND_OFFSET = (0.04, -0.03, -0.135, 1.2e-3, -0.8e-3, 0.1e-3)  # a raw record at rest


def test_a_raw_stream_stepping_to_zero_on_all_six_channels_is_a_box_bias():
    check = BiasStepCheck(step_n=0.05, band_n=0.015)
    rng = np.random.default_rng(1)
    for _ in range(5000):  # the tool's weight and offsets with the sensor's noise: never
        w = np.asarray(GRAVITY_AND_OFFSET) + rng.normal(0, [0.003] * 3 + [3e-5] * 3)
        assert not check(w)
    zeroed = rng.normal(0, [0.003] * 3 + [3e-5] * 3)
    assert check(zeroed) and check.count == 1
    assert not check(rng.normal(0, [0.003] * 3 + [3e-5] * 3))  # already zero: no new step


def test_a_release_that_keeps_the_tools_weight_and_a_nan_are_no_bias_step():
    check = BiasStepCheck(step_n=0.05, band_n=0.015)
    check((0.0, 0.0, -1.2, 0.0, 0.0, 0.0))  # in contact
    assert not check(GRAVITY_AND_OFFSET)  # the needle out at once: the weight stays
    check((0.0, 0.0, -1.2, 0.0, 0.0, 0.0))
    assert not check((math.nan,) * 6)  # the force limit trips on it, not this check
    check((0.0, 0.0, -1.2, 0.0, 0.0, 0.0))
    assert not check((0.0, 0.0, 0.0, 0.0, 0.0, 0.01))  # one torque channel not zeroed


def test_deep_with_no_force_for_the_hold_time_is_implausible_and_a_force_resets_it():
    check = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.3)
    ms = 1_000_000
    assert check.update(0, 1.5, 0.0, 1) is None
    assert check.update(200 * ms, 1.5, 0.001, 2) is None  # not yet held long enough
    assert check.update(250 * ms, 1.5, 0.5, 3) is None  # a real force: no trip
    assert check.update(300 * ms, 0.8, 0.0, 4) is None  # shallower than the depth: believable
    assert check.update(400 * ms, 1.2, math.nan, 5) is None
    detail = check.update(750 * ms, 1.2, math.nan, 6)  # NaN counts as no force
    assert detail and "1.200 mm past the surface" in detail and check.count == 1


def test_a_force_that_does_not_follow_the_travel_is_implausible_even_if_it_looks_real():
    check = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.4)
    ms, found = 1_000_000, None
    for i in range(25):  # 40 ms poses: the tip 1.2 -> 2.2 mm, the force a constant 0.08 N
        found = found or check.update(40 * ms * i, 1.2 + 0.04 * i, 0.08 + 0.001 * (i % 2), i)
    assert found and "while the tip travelled" in found


def test_a_re_zeroed_reading_is_caught_through_sensor_noise_and_noisy_tissue_is_not():
    """The failure a window's max-min swing had: a noise spike of a few mN made a dead reading
    look as if it answered the travel. A fit against depth sees through it, both ways."""
    rng = np.random.default_rng(7)
    ms = 1_000_000
    for trial in range(200):  # 40 ms poses, 0.88 mm/s descent, 6 mN of noise on |F|
        check = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.6)
        dead = tissue = None
        for i in range(20):
            depth = 1.05 + 0.035 * i
            noise = float(rng.normal(0.0, 0.006))
            dead = dead or check.update(40 * ms * i, depth, 0.16 + noise, i)
        assert dead and "per 0.3 mm" in dead, trial
        check = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.6)
        for i in range(20):  # the same noise on a tissue of 0.15 N/mm, soft for this rig
            depth = 1.05 + 0.035 * i
            noise = float(rng.normal(0.0, 0.006))
            tissue = tissue or check.update(40 * ms * i, depth, 0.15 * depth + noise, i)
        assert tissue is None, (trial, tissue)


def test_a_viscoelastic_turnaround_whose_force_leads_its_depth_is_not_implausible():
    """At the bottom of a 0.42 Hz sine the phantom's force peaks before its depth does: a line
    through force against depth explains little there, but the force spreads over tens of mN.
    (The fit alone stopped sessions on the mock this way.)"""
    rng = np.random.default_rng(3)
    ms, w = 1_000_000, 2 * math.pi * 0.42
    for lead_s in (0.1, 0.2, 0.3):
        check = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.3)
        for i in range(200):  # 8 s of 40 ms poses, several turnarounds
            t = 0.04 * i
            depth = 1.8 + 0.8 * math.sin(w * t)
            force = 0.3 * (1.8 + 0.8 * math.sin(w * (t + lead_s))) ** 1.4
            noisy = force + float(rng.normal(0.0, 0.004))
            assert check.update(40 * ms * i, depth, noisy, i) is None, (lead_s, t)


def test_a_tissue_left_behind_by_a_fast_withdrawal_is_not_implausible_a_dead_sensor_is():
    """On a fast sine's way up the phantom does not follow the needle (no adhesion): its force
    is zero with the tip still a millimetre past the surface found. A session stopped on that
    (`force implausible`, a CI run). Nothing is judged while the tip is withdrawn from its
    deepest point; a sensor that reads nothing is still caught as the tip goes back down."""
    ms, w = 1_000_000, 2 * math.pi * 0.54
    rng = np.random.default_rng(5)

    def depth_at(t: float) -> float:
        return 0.1 + 1.445 * (1 - math.cos(w * t))  # 0.1 .. 2.99 mm past the surface found

    for trial in range(20):
        left_behind = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.3)
        dead = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.3)
        caught = None
        for i in range(150):  # 6 s of 40 ms poses: three periods
            t = 0.04 * i + 0.005 * trial
            d = depth_at(t)
            rising = math.sin(w * t) > 0  # deepening
            force = 0.6 * d**1.3 if rising else max(0.0, 0.6 * d**1.3 - 1.2 * (2.99 - d))
            noisy = abs(force + float(rng.normal(0.0, 0.004)))
            assert left_behind.update(40 * ms * i, d, noisy, i) is None, (trial, t, d)
            caught = caught or dead.update(40 * ms * i, d, abs(float(rng.normal(0, 0.004))), i)
        assert caught and "below 0.02 N" in caught, trial


def test_a_tissue_that_answers_the_travel_and_a_stalled_reading_are_not_implausible():
    check = IndentationCheck(depth_mm=1.0, floor_n=0.02, hold_s=0.4)
    ms = 1_000_000
    for i in range(25):  # the tissue answers: 0.3 N/mm
        assert check.update(40 * ms * i, 1.2 + 0.04 * i, 0.3 * (0.2 + 0.04 * i), i) is None
    check.reset()
    for i in range(25):  # the wrench stream stalled: the same reading count, nothing judged
        assert check.update(40 * ms * i, 1.2 + 0.04 * i, 0.0, 7) is None


def test_the_depth_guard_refuses_a_target_past_the_window_and_non_finite_targets():
    guard = DepthGuard(lambda pose: np.asarray(pose[:3], float), limit_mm=5.0)
    assert guard.check([0, 0, -100, 0, 0, 0]) is None  # no surface yet: nothing to judge by
    guard.set_surface([0, 0, -12.0], [0, 0, 1])
    assert guard.check([3, 2, -16.9, 0, 0, 0]) is None
    detail = guard.check([0, 0, -17.2, 0, 0, 0])
    assert detail and "5.200 mm past the surface" in detail
    assert "not six finite numbers" in guard.check([0, 0, math.nan, 0, 0, 0])
    assert guard.refused == 2
    guard.set_surface([0, 0, -12.0], [0, math.sin(0.5), math.cos(0.5)])  # a tilted plane
    assert guard.depth_mm([0, 0, -13.0, 0, 0, 0]) == pytest.approx(math.cos(0.5))


class _Platform:
    """A platform that moves toward its last target at `speed` per POS? (one step each)."""

    def __init__(self, speed_mm: float):
        self.pose = np.zeros(6)
        self.target = np.zeros(6)
        self.speed = speed_mm
        self.moves: list[tuple[np.ndarray, np.ndarray]] = []  # (target, pose reported before)
        self._reported = self.pose.copy()

    def position(self):
        d = self.target - self.pose
        n = float(np.linalg.norm(d))
        self.pose = self.target.copy() if n <= self.speed else self.pose + d * self.speed / n
        self._reported = self.pose.copy()
        return tuple(self.pose)

    def move(self, target):
        self.target = np.asarray(target, float)
        self.moves.append((self.target.copy(), self._reported.copy()))

    def on_target(self):
        return {"X": bool(np.allclose(self.pose, self.target))}


def test_a_leased_move_never_commands_more_than_one_lease_ahead_of_the_reported_pose(
    monkeypatch,
):
    monkeypatch.setattr("rig.motion.STEP_S", 0.0)
    hx = _Platform(speed_mm=0.07)
    goal = [1.0, -2.0, -6.0, 0.0, 0.0, 0.0]
    end = leased_move(hx, goal, lease=0.3, lever_mm=50.0, check=lambda: None)
    assert np.allclose(end, goal)
    ahead = [float(np.linalg.norm(t[:3] - p[:3])) for t, p in hx.moves]
    assert max(ahead) <= 0.3 + 1e-9 and len(hx.moves) > 6.3 / 0.3


def test_a_leased_rotation_is_leased_by_the_tips_arc(monkeypatch):
    monkeypatch.setattr("rig.motion.STEP_S", 0.0)
    hx = _Platform(speed_mm=0.2)  # (deg per step for U V W)
    leased_move(hx, [0, 0, 0, 4.0, 0, 0], lease=0.3, lever_mm=50.0, check=lambda: None)
    arc_per_deg = 50.0 * math.pi / 180
    ahead = [float(np.linalg.norm(t[3:] - p[3:])) * arc_per_deg for t, p in hx.moves]
    assert max(ahead) <= 0.3 + 1e-9


def test_a_leased_move_stops_commanding_once_check_raises_or_until_holds(monkeypatch):
    monkeypatch.setattr("rig.motion.STEP_S", 0.0)
    hx = _Platform(speed_mm=0.05)
    calls = []

    def check():
        calls.append(1)
        if len(calls) > 5:
            raise RuntimeError("latched")

    with pytest.raises(RuntimeError, match="latched"):
        leased_move(hx, [0, 0, -5, 0, 0, 0], lease=0.3, lever_mm=50.0, check=check)
    assert len(hx.moves) == 5
    hx2 = _Platform(speed_mm=0.05)
    pose = leased_move(hx2, [0, 0, -5, 0, 0, 0], lease=0.3, lever_mm=50.0, check=lambda: None,
                       until=lambda: hx2.pose[2] < -1.0)  # fmt: skip
    assert -1.2 < pose[2] < -1.0 and abs(hx2.moves[-1][0][2] - pose[2]) <= 0.3 + 0.05


def test_an_estimate_is_compared_with_the_force_measured_at_its_volume_time_not_on_arrival():
    agree = EstimateAgreement(limit_n=0.2, hold_s=0.3)
    ms = 1_000_000
    for k in range(1000):  # 2 s of readings at 500 Hz: a ramp of 0.5 N/s
        agree.record(2 * ms * k, 0.5 * (2 * ms * k) / 1e9)
    assert agree.measured_at(1000 * ms) == pytest.approx(0.5)
    assert agree.measured_at(5000 * ms) is None  # nothing within 20 ms: no judgement
    for i in range(20):  # estimates of volumes 60 ms old: right about their time, not "now"
        t = 1000 * ms + 50 * ms * i
        assert agree.update(t, 0.5 * t / 1e9 + 0.05) is None
    assert agree.judged == 20 and agree.disagreeing == 0


def test_a_lasting_disagreement_trips_a_short_one_does_not_and_nan_never_agrees():
    agree = EstimateAgreement(limit_n=0.2, hold_s=0.3)
    ms = 1_000_000
    for k in range(1500):
        agree.record(2 * ms * k, 0.0)  # a re-zeroed sensor: nothing, at any depth
    assert agree.update(100 * ms, 0.6) is None  # one disagreeing estimate: not yet
    assert agree.update(200 * ms, 0.05) is None  # agreeing again: the hold restarts
    assert agree.update(300 * ms, 0.6) is None
    assert agree.update(500 * ms, 0.6) is None
    detail = agree.update(600 * ms, 0.7)
    assert detail and "safety.disagree_n = 0.2 N for 0.30 s" in detail and agree.count == 1
    assert agree.update(1000 * ms, math.nan) is None
    assert agree.update(1400 * ms, math.nan) is not None  # an estimator that says NaN

"""`rig bench kill` on five sessions, one killed in each phase: the benchmark runs, its figures
hang together, and what it measured keeps the session's promise (one lease to go after a
SIGKILL; referencing excepted, where the controller's own FRF goes home, away from the surface).

Nothing here bounds a time: how late the kill lands or how slowly the machine streams only
changes how far into a phase a trial is, never the bound a trial is judged by.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import pytest

from rig.bench import NAMES, kill, proc

pytestmark = pytest.mark.integration

SEED = 4


@pytest.fixture(scope="module")
def five(tmp_path_factory):
    trials, ctx = kill.run_trials(5, SEED, tmp_path_factory.mktemp("bench-kill"))
    return trials, ctx


def test_the_benchmark_is_one_of_rig_bench():
    assert "kill" in NAMES


def test_the_plan_goes_round_the_phases_with_delays_inside_their_spans():
    plan = kill.kill_plan(10, SEED)
    assert plan == kill.kill_plan(10, SEED)  # seeded
    assert sorted(p for p, _ in plan[:5]) == sorted(kill.PHASES)
    assert [p for p, _ in plan[5:]] == [p for p, _ in plan[:5]]
    assert plan[4][0] == "referencing"  # after a kill has left the platform away from home
    for phase, delay in plan:
        assert 0.0 <= delay <= kill.PHASES[phase][1]


def test_too_few_trials_are_refused_before_anything_starts():
    with pytest.raises(SystemExit, match="--trials 0"):
        kill.run(argparse.Namespace(trials=0, seed=SEED))


def test_each_trial_killed_its_session_in_the_phase_it_was_planned_for(five):
    trials, _ = five
    assert sorted(t["phase"] for t in trials) == sorted(kill.PHASES)
    for t in trials:
        assert t["killed_in"] == t["phase"], t
        assert t["t_rest_ns"] > t["t_kill_ns"], t
        assert len(t["pose_kill"]) == len(t["pose_rest"]) == 6


def test_the_travel_and_the_force_come_from_the_mock_and_its_truth(five):
    trials, _ = five
    for t in trials:
        assert math.isfinite(t["travel_mm"]) and t["travel_mm"] >= 0.0, t
        if t["pose_rest"] == t["pose_kill"]:  # already at rest when killed: no travel
            assert t["travel_mm"] == 0.0, t
        assert t["force_rows"] > 0, t  # the world's tip rows between the kill and rest
        assert math.isfinite(t["peak_force_n"]) and t["peak_force_n"] >= 0.0, t


def test_after_a_kill_the_platform_goes_at_most_one_lease(five):
    trials, ctx = five
    assert ctx["lease_mm"] == 0.3  # safety.motion_lease_mm's default, what the bench runs with
    for t in trials:
        if t["phase"] == "referencing":  # FRF: the controller's own move home
            kill_pose, rest = np.array(t["pose_kill"]), np.array(t["pose_rest"])
            assert np.allclose(rest, 0.0, atol=1e-6) and rest[2] >= kill_pose[2], t
        else:
            assert t["travel_mm"] <= ctx["lease_mm"] + kill.TOLERANCE_MM, t


def test_the_report_tabulates_every_phase_and_names_the_largest_travel(five):
    trials, ctx = five
    text = kill.report(trials, ctx, SEED)
    rows = {line.split(" | ")[0][2:]: line for line in text.splitlines() if line.startswith("| ")}
    for phase in kill.PHASES:
        assert rows[phase].startswith(f"| {phase} | 1 | "), text
    moving = [t for t in trials if t["phase"] != "referencing"]
    worst = max(moving, key=lambda t: t["travel_mm"])
    line = f"referencing excluded: **{1e3 * worst['travel_mm']:.1f} µm** ({worst['phase']}"
    assert line in text and "within the 350 µm bound over 4 trials" in text, text
    own = next(t for t in trials if t["phase"] == worst["phase"])
    cells = rows[worst["phase"]].split(" | ")
    assert float(cells[4]) == pytest.approx(1e3 * own["travel_mm"], abs=0.05)  # max travel
    assert float(cells[5]) == pytest.approx(own["peak_force_n"], abs=5e-4)


def test_the_benchmark_leaves_no_process_behind(five):
    deadline = time.monotonic() + 10
    while True:
        left = [p for p in proc.descendants(os.getpid()) if p != os.getpid()]
        left = [p for p in left if proc.role_of(p) in ("rig mock", "rig session",
                                                        "rig mock: oct render")]  # fmt: skip
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert not left, [proc.role_of(p) for p in left]

"""Moves that never leave the hexapod far to go: targets streamed lease by lease.

A single MOV to a far target is a promise the controller keeps whatever happens to the program
that sent it: SIGKILL, a crash, a hung interpreter or a pulled cable leave the platform
travelling to it. The trajectory executor already streams targets one command period apart; the
approach, the contact search and the retract do the same here: each MOV lies at most one lease
(safety.motion_lease_mm, or motion_lease_s at the move's speed, the shorter) ahead of the pose
the controller has just reported, along the straight line to the goal. Lose the program, and
the platform stops within one lease.

Distances are needle-tip travel: a rotation counts as the arc the tip would sweep at
`lever_mm` from the platform's pivot, so a reorientation is leased as tightly as a push.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from drivers.hexapod.errors import MotionRefused

STEP_S = 0.02  # one lease step: POS?, then the next MOV (the platform never waits on a step)
ARRIVED_MM = 1e-4  # a move shorter than this is one MOV to the goal


class MotionTimeout(RuntimeError):
    """The platform did not reach the goal in time (it stopped short, or was blocked)."""


def lease_mm(cfg_safety: Any, speed: float) -> float:
    """The lease for a move at `speed` (mm/s): the shorter of the distance and the time lease."""
    return float(min(cfg_safety["motion_lease_mm"], cfg_safety["motion_lease_s"] * speed))


def leased_move(
    hexapod: Any,
    goal: Sequence[float],
    *,
    lease: float,
    lever_mm: float,
    check: Callable[[], Any],
    until: Callable[[], bool] | None = None,
    timeout_s: float = 60.0,
) -> np.ndarray:
    """Stream MOVs to `goal`, each at most `lease` mm of tip travel ahead of the measured pose;
    `check()` runs before every command (it raises to stop: the latch, a held signal), and
    `until()` ends the move early (the caller halts the platform). The last measured pose."""
    goal = np.asarray(goal, float)
    start = np.asarray(tuple(hexapod.position()), float)
    weight = np.array([1.0, 1.0, 1.0] + [lever_mm * math.pi / 180.0] * 3)
    delta = (goal - start) * weight
    length = float(np.linalg.norm(delta))
    if not (lease > 0 and math.isfinite(lease)):
        raise ValueError(f"motion lease = {lease!r} mm: must be a finite number > 0")
    deadline = time.monotonic() + timeout_s
    pose = start
    while True:
        check()
        if until is not None and until():
            return pose
        done = 1.0 if length < ARRIVED_MM else float((pose - start) * weight @ delta) / length**2
        ahead = min(1.0, max(0.0, done) + lease / max(length, ARRIVED_MM))
        try:
            hexapod.move((start + ahead * (goal - start)).tolist())
        except MotionRefused:  # the stop came between check() and the write: its error
            check()
            raise
        if ahead >= 1.0 and all(hexapod.on_target().values()):
            return np.asarray(tuple(hexapod.position()), float)
        if time.monotonic() > deadline:
            raise MotionTimeout(
                f"hexapod did not reach {np.round(goal, 4).tolist()} within {timeout_s:g} s "
                f"(last pose {np.round(pose, 4).tolist()})"
            )
        time.sleep(STEP_S)
        pose = np.asarray(tuple(hexapod.position()), float)

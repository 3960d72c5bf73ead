"""`rig jog`: set a needle over a phantom by hand, in small steps, through the armed safety path.

A lab's first positioning is done by eye, a step at a time. Every step here is the stack's own
leased move (rig.procedure.Procedure.move_and_wait) on the rig opened as a session opens it
(rig.interactive.RigRuntime): the force limit, the stale-stream watchdogs, the depth guard, the
workspace check and the stop latch all hold, and a trip sends `#24` as in a session. Nothing
moves but by a key; SPACE trips the latch at once, whatever is moving.

`Jog` is the state and the moves (testable without a terminal); `rig.commands.jog` draws it and
reads the keys.
"""

from __future__ import annotations

import datetime as _dt
import getpass
import math
import queue
import threading
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from rig import safety
from rig.devices import SessionError
from rig.interactive import LatchTripped, RigRuntime
from rig.procedure import Tripped

STEPS_MM = (0.01, 0.05, 0.1, 0.5, 1.0, 2.0)
AXES_KEYS = {"x": (0, -1), "X": (0, 1), "y": (1, -1), "Y": (1, 1), "z": (2, -1), "Z": (2, 1)}
NEEDLE_KEYS = {"i": 1, "o": -1}  # in along the needle (deeper), out
POSITION_NAME_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_"


class Jog:
    """One jog: the opened rig, the step size, the last message, and one move at a time."""

    def __init__(self, rt: RigRuntime, positions: Path, operator: str | None = None):
        self.rt = rt
        self.positions = Path(positions)
        self.operator = operator or getpass.getuser()
        self.step_index = STEPS_MM.index(0.1)
        self.message = "ready: nothing moves but by your keys; SPACE stops"
        self._jobs: queue.Queue = queue.Queue()
        self._busy = threading.Event()
        self.finished = 0  # moves (and tares, clears) done: the screen numbers its messages
        self._closed = threading.Event()
        self._worker = threading.Thread(target=self._work, name="jog-moves", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ what the screen shows
    @property
    def step_mm(self) -> float:
        return STEPS_MM[self.step_index]

    def snapshot(self) -> dict[str, Any]:
        rt = self.rt
        pose = np.asarray(tuple(rt.devices.hexapod.position()), float)
        trip = rt.latch.tripped
        ring = rt.wrenches
        force = (
            float(np.linalg.norm(ring.tip[(ring.count - 1) % ring.size])) if ring.count else None
        )
        return {
            "pose": pose,
            "tip": rt.procedure.geometry.tip(pose),
            "above_surface_mm": rt.height_above_surface(pose),
            "force_n": force,
            "limit_n": rt.cfg["safety"]["force_limit_n"],
            "step_mm": self.step_mm,
            "trip": trip,
            "busy": self._busy.is_set(),
            "message": self.message,
            "finished": self.finished,
        }

    # ------------------------------------------------------------------ keys
    def key(self, k: str) -> None:
        """One key of the jog (the UI's name-entry mode aside)."""
        if k == " ":
            self.stop("SPACE in rig jog")
        elif k in AXES_KEYS:  # the step as it is now: a later `]` never resizes this move
            axis, sign = AXES_KEYS[k]
            d = sign * self.step_mm
            self._move(lambda p: _moved(p, axis, d), f"{'XYZ'[axis]} {d:+g} mm")
        elif k in NEEDLE_KEYS:
            d = NEEDLE_KEYS[k] * self.step_mm
            self._move(lambda p: self._along_needle(p, d),
                       f"{'in' if d > 0 else 'out'} {abs(d):g} mm along the needle")  # fmt: skip
        elif k == "a":
            self._move(self._approach_pose, "to the approach height above the expected surface")
        elif k == "]":
            self.step_index = min(self.step_index + 1, len(STEPS_MM) - 1)
            self.message = f"step {self.step_mm:g} mm"
        elif k == "[":
            self.step_index = max(self.step_index - 1, 0)
            self.message = f"step {self.step_mm:g} mm"
        elif k == "t":
            self._run(self._tare, "tare")
        elif k == "c":
            self._run(self._clear, "clear the stop and retract")

    def stop(self, why: str) -> None:
        """The latch, from the UI thread: `#24` first, whatever the worker is doing."""
        if self.rt.latch.trip(safety.OPERATOR, why):
            self.message = f"STOP: {why}"

    # ------------------------------------------------------------------ the moves
    def _along_needle(self, pose: np.ndarray, d_mm: float) -> np.ndarray:
        out = pose.copy()
        out[:3] += d_mm * self.rt.procedure.geometry.needle_world(pose[3:])
        return out

    def _approach_pose(self, pose: np.ndarray) -> np.ndarray:
        """Along the needle to session.approach_height_mm above the expected surface."""
        h = self.rt.height_above_surface(pose) - self.rt.cfg["session"]["approach_height_mm"]
        return self._along_needle(pose, h)

    def _speed(self, target: np.ndarray) -> float:
        """Full speed far above the expected surface; the contact search's speed near it."""
        s, hx = self.rt.cfg["session"], self.rt.cfg["hexapod"]
        near = self.rt.height_above_surface(target) < s["approach_height_mm"] - 1e-6
        return float(s["approach_speed"] if near else hx["max_velocity"])

    def _move(self, target_of, what: str) -> None:
        def move():
            pose = np.asarray(tuple(self.rt.devices.hexapod.position()), float)
            target = target_of(pose)
            speed = self._speed(target)
            self.rt.devices.hexapod.set_velocity(speed)
            self.rt.procedure.move_and_wait(
                target, timeout_s=_timeout(pose, target, speed), speed=speed
            )
            return f"moved {what}"

        self._run(move, what)

    def _tare(self) -> str:
        self.rt.tare_here()
        return "tared here (the force now reads from this zero)"

    def _clear(self) -> str:
        trip = self.rt.latch.tripped
        if trip is None:
            return "the latch is clear"
        self.rt.clear_latch(self.operator, retract=True)
        return f"stop cleared by {self.operator} ({trip.cause}); retracted"

    def _run(self, fn, what: str) -> None:
        if self._busy.is_set():
            self.message = f"busy: {what} not started (one move at a time)"
            return
        self._busy.set()
        self.message = f"{what} ..."
        self._jobs.put(fn)

    def _work(self) -> None:
        while not self._closed.is_set():
            try:
                fn = self._jobs.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.message = fn()
            except (Tripped, LatchTripped):
                trip = self.rt.latch.tripped
                self.message = f"STOPPED: {trip.cause}: {trip.detail}" if trip else "stopped"
            except (SessionError, ValueError) as e:  # a refused move or tare: said, not raised
                self.message = f"refused: {e}"
            except Exception as e:  # a device fault: shown; the latch says whether it stopped
                self.message = f"failed: {type(e).__name__}: {e}"
            finally:
                self.finished += 1
                self._busy.clear()

    # ------------------------------------------------------------------ named positions
    def save(self, name: str) -> str:
        """The present pose as [positions.NAME] of the positions file (other names kept)."""
        if not name or any(ch not in POSITION_NAME_CHARS for ch in name):
            self.message = f"position name {name!r}: letters, digits, - and _ only"
            return self.message
        snap = self.snapshot()
        data: dict[str, Any] = {}
        if self.positions.exists():
            try:
                data = tomllib.loads(self.positions.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
                self.message = f"not saved: {self.positions} cannot be read ({e}); nothing changed"
                return self.message
        data.setdefault("positions", {})[name] = {
            "pose": [round(float(v), 6) for v in snap["pose"]],
            "tip_mm": [round(float(v), 6) for v in snap["tip"]],
            "above_surface_mm": round(float(snap["above_surface_mm"]), 6),
            "saved": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        }
        tmp = self.positions.with_name(self.positions.name + ".tmp")
        tmp.write_text("# rig jog positions: platform pose X Y Z [mm] U V W [deg], needle tip [mm]\n"
                       + tomli_w.dumps(data), encoding="utf-8")  # fmt: skip
        tmp.replace(self.positions)
        self.message = f"saved position {name!r} to {self.positions}"
        return self.message

    def close(self) -> None:
        """Quitting never leaves a move running: a move still under way is stopped (#24)."""
        if self._busy.is_set():
            self.stop("rig jog quit while moving")
        self._closed.set()
        self._worker.join(5.0)


def _moved(pose: np.ndarray, axis: int, d: float) -> np.ndarray:
    out = pose.copy()
    out[axis] += d
    return out


def _timeout(a: np.ndarray, b: np.ndarray, speed: float) -> float:
    return 2.0 * float(np.linalg.norm((b - a)[:3])) / max(speed, 1e-6) + 10.0


def describe_trip(trip: safety.Trip | None) -> str:
    if trip is None:
        return "clear"
    return f"STOPPED: {trip.cause}: {trip.detail}  (c: clear it and retract)"


def force_text(force: float | None, limit: float) -> str:
    if force is None:
        return "no reading yet"
    if not math.isfinite(force):
        return f"{force} N (not finite: the limit trips)"
    return f"{force:.3f} N of {limit:g} N"

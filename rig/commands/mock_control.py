"""`rig mock --control-stdin`: faults and questions for a running mock rig, one JSON line each.

A test, or a lab checking how its own tools react, drives the simulated devices from outside
their process: each stdin line is `{"id": any, "do": NAME, "args": {...}}`, and the answer is
one stdout line `{"control": id, "ok": true, "value": ...}` (or `"ok": false, "error": ...`).
Only the names in CONTROLS exist; their arguments are checked by the devices themselves; a
line that is not one of them is answered with an error and changes nothing. Nothing here
evaluates or unpickles anything.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, TextIO

MAX_LINE = 4096  # a control line is a few hundred bytes


def _pose_at(rig: Any, args: dict) -> list[float]:
    return [float(v) for v in rig.hexapod.pose_at(int(args["t_ns"]))]


def _tip_force_at(rig: Any, args: dict) -> list[float]:
    """The true tip force (N, the tip frame) at `t_ns`, no later than now: what the needle felt,
    whatever the sensor said (a test's oracle estimator, a lab checking its own model)."""
    return [float(v) for v in rig.world.tip_force_at(int(args["t_ns"]))]


CONTROLS: dict[str, Callable[[Any, dict], Any]] = {
    "netft.set_faults": lambda rig, a: rig.netft.set_faults(**a),
    "oct.set_faults": lambda rig, a: rig.oct.set_faults(**a),
    "oct.close": lambda rig, a: rig.oct.close(),
    "hexapod.drop_clients": lambda rig, a: rig.hexapod.drop_clients(),
    "hexapod.command_log": lambda rig, a: [
        [int(t), str(c)] for t, c in list(rig.hexapod.command_log)
    ],
    "hexapod.pose_at": _pose_at,
    "world.tip_force_at": _tip_force_at,
    "truth.flush": lambda rig, a: None if rig.truth is None else rig.truth.flush(),
}


def answer(rig: Any, line: str) -> dict:
    """The reply to one control line (never raises)."""
    msg = None
    try:
        if len(line) > MAX_LINE:
            raise ValueError(f"a control line of {len(line)} characters (at most {MAX_LINE})")
        msg = json.loads(line)
        if not isinstance(msg, dict):
            raise ValueError("a control line is a JSON object")
        name, args = msg.get("do"), msg.get("args", {})
        if name not in CONTROLS:
            raise ValueError(f"do = {name!r}: not one of {sorted(CONTROLS)}")
        if not isinstance(args, dict):
            raise ValueError(f"args = {args!r}: must be an object")
        value = CONTROLS[name](rig, args)
        return {"control": msg.get("id"), "ok": True, "value": value}
    except Exception as e:  # noqa: BLE001 - a bad line must never take the mock rig down
        ident = msg.get("id") if isinstance(msg, dict) else None
        return {"control": ident, "ok": False, "error": f"{type(e).__name__}: {e}"}


def serve(rig: Any, stdin: TextIO, stdout: TextIO, lock) -> None:
    """Answer control lines until stdin closes."""
    for line in stdin:
        if not line.strip():
            continue
        reply = json.dumps(answer(rig, line.strip()))
        with lock:
            stdout.write(reply + "\n")
            stdout.flush()

"""The contact search: the needle along its axis until the tip force passes the threshold.

Part of the procedure (rig.procedure.Procedure.find_contact), kept apart because it is the one
step that pushes toward the tissue with no contact yet: its reach is bounded three ways, by
session.max_approach_mm, by the hexapod's workspace and by the geometric guard
(safety.surface_window_mm past the expected surface), and it advances lease by lease
(rig.motion), so a session that dies mid-search leaves the platform within one lease.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from rig.devices import SessionError
from rig.motion import MotionTimeout, lease_mm, leased_move

Procedure = Any  # rig.procedure.Procedure, which calls these (named, not imported: no cycle)


def find_contact(
    proc: Procedure,
    above: np.ndarray,
    orientation: Sequence[float],
    threshold_n: float | None = None,
) -> np.ndarray:
    """Slow approach along the needle until the tip force passes the contact threshold
    (session.contact_threshold_n, or `threshold_n`)."""
    s = proc.cfg["session"]
    hx = proc.hexapod
    direction = proc.geometry.needle_world(orientation)
    if not proc.has_sensor:
        return _contact_at_surface(proc, above, direction)
    travel, edge = search_travel(proc, above, direction)
    window = float(proc.cfg["safety"]["surface_window_mm"])
    to_window = s["approach_height_mm"] + window * proc.depth_scale(orientation)
    if to_window < travel:  # the geometric guard: never far past the expected surface
        travel, edge = to_window, ""
    end = above.copy()
    end[:3] += travel * direction
    recent = proc.fanout.recent_tips
    recent.clear()
    threshold = s["contact_threshold_n"] if threshold_n is None else threshold_n

    def touching() -> bool:
        window_tips = list(recent)
        return len(window_tips) >= recent.maxlen and bool(
            float(np.linalg.norm(np.mean(window_tips, axis=0))) > threshold
        )

    hx.set_velocity(s["approach_speed"])
    proc.say(
        f"contact search: up to {travel:.2f} mm along the needle at {s['approach_speed']:g} mm/s"
    )
    try:
        proc.check_latch("approach")
        try:
            leased_move(
                hx, end, lease=lease_mm(proc.cfg["safety"], s["approach_speed"]),
                lever_mm=proc.lever_mm, check=lambda: proc.check_latch("approach"),
                until=touching, timeout_s=3.0 * travel / s["approach_speed"] + 10.0,
            )  # fmt: skip
        except (
            MotionTimeout
        ) as e:  # a loaded host steps the leases slowly: say so, not "no contact"
            if not touching():
                raise SessionError(f"contact search: {e}") from e
        # at the window's end: the force of the last steps may still be on its way (a loaded
        # host delays the wrench stream; a stream that has stopped trips its watchdog first)
        sf = proc.cfg["safety"]
        grace_s = 1.0 + sf["wrench_stale_periods"] / proc.cfg["ftsensor"]["rate_hz"]
        deadline = time.monotonic() + grace_s
        while not touching() and time.monotonic() < deadline:
            proc.check_latch("approach")
            time.sleep(0.005)
        if not touching():
            if edge:
                within = f"{travel:.3f} mm, at the hexapod's workspace {edge}"
            elif travel == to_window:
                within = (f"{travel:.3f} mm, safety.surface_window_mm = {window:g} mm past "
                          f"the expected surface (session.surface_z_mm = "
                          f"{s['surface_z_mm']:g} mm)")  # fmt: skip
            else:
                within = f"session.max_approach_mm = {s['max_approach_mm']} mm"
            raise SessionError(
                f"no contact within {within} (tip force stayed below "
                f"session.contact_threshold_n = {threshold} N)"
            )
        hx.halt()
        deadline = time.monotonic() + 5.0
        while hx.is_moving() and time.monotonic() < deadline:
            time.sleep(0.005)
        contact = np.asarray(tuple(hx.position()), float)
    finally:
        proc._full_speed_unless_tripped()
    proc.fanout.publish_event(
        "contact",
        f"tip force reached session.contact_threshold_n = {threshold} N at pose "
        f"{np.round(contact, 4).tolist()}",
    )
    return contact


def search_travel(proc: Procedure, above: np.ndarray, direction: np.ndarray) -> tuple[float, str]:
    """How far the contact search may go along the needle: session.max_approach_mm, or less
    where the workspace ends first (then also which limit), so that the search's one MOV is
    never refused for a far end the tip would only reach without contact."""
    travel, edge = float(proc.cfg["session"]["max_approach_mm"]), ""
    lo, hi = (np.asarray(tuple(p), float) for p in proc.hexapod.limits())
    for i, axis in enumerate("XYZ"):
        d = float(direction[i])
        if abs(d) < 1e-12:
            continue
        room = (above[i] - lo[i]) / -d if d < 0 else (hi[i] - above[i]) / d
        room -= 1e-6  # stay inside the (inclusive) limit after rounding
        if room < travel:
            travel, edge = (
                room,
                f"{'min' if d < 0 else 'max'} {axis} = {lo[i] if d < 0 else hi[i]:g} mm",
            )
    if not travel > 0:
        raise SessionError(
            f"the contact search starts at the hexapod's workspace {edge}: no room to approach"
        )
    return travel, edge


def _contact_at_surface(proc: Procedure, above: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """No sensor, no search by force: the tip goes, slowly, to the configured surface."""
    s = proc.cfg["session"]
    contact = above.copy()
    contact[:3] += s["approach_height_mm"] * direction
    proc.hexapod.set_velocity(s["approach_speed"])
    try:
        proc.move_and_wait(
            contact, s["approach_height_mm"] / s["approach_speed"] + 10.0, s["approach_speed"]
        )
    finally:
        proc._full_speed_unless_tripped()
    proc.fanout.publish_event(
        "contact",
        f"no force sensor: contact taken at session.surface_z_mm = {s['surface_z_mm']:g} mm",
    )
    return np.asarray(tuple(proc.hexapod.position()), float)

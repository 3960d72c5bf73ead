"""`rig bench kill`: how far the platform goes after `rig session` is SIGKILLed (issue #21).

SIGKILL cannot be caught: no #24 is sent, and the controller keeps going to the last MOV it was
given. What bounds the damage is that the session never puts a MOV further ahead of the pose
than one lease (rig.motion; [safety] motion_lease_mm, motion_lease_s), and streams trajectories
one command period at a time. This measures that promise where it matters, in the physical
world: one mock rig (`rig mock --control-stdin`, its own process) outlives every session, as a
real controller would; each trial starts a `rig session`, waits for one phase's line on its
output, kills it at a seeded random moment into that phase, and reads from the mock the true
pose at the kill and once the platform is at rest (the tip travel after the kill), and from
its truth file the true tip force from the kill to rest (a kill in contact leaves the needle
in the phantom, so what it still pushes there is the harm).

Referencing is the exception: FRF is the controller's own move to its home, above and away from
the surface, which no lease shortens; it is reported, not bounded.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

# phase -> (the session's line that starts it, or the experiment file; the span of kill delays
# into it, s: each shorter than the phase lasts with the bench's settings, so a kill lands in it)
PHASES: dict[str, tuple[str, float]] = {
    "referencing": ("hexapod: referencing", 0.4),
    "approach": ("above the expected surface", 1.0),
    "contact search": ("contact search:", 1.2),
    "trajectory": ("exp-000.h5", 1.5),
    "retract": ("hexapod: retracting", 0.8),
}
DURATION_S = 2.0  # each experiment's trajectory
TOLERANCE_MM = 0.05  # beyond the lease: the platform's own deceleration, the POS? lag
# a contact search long enough to be caught in (1.5 mm at 1 mm/s), a retract of a second; a
# force limit the phantom never reaches (a threshold stop would end the trial's phase early);
# stale limits a loaded machine does not reach; a quarter of the OCT depth (the mock's renderer)
SESSION = {
    "session": {"approach_height_mm": 1.5, "approach_speed": 1.0, "retract_mm": 10.0},
    "safety": {"force_limit_n": 8.0, "wrench_stale_periods": 500, "volume_stale_periods": 60},
    "bus": {"endpoint": "tcp://127.0.0.1:0", "estimate_endpoint": "tcp://127.0.0.1:0"},
}
LIGHT_OCT = {"oct": {"shape": [32, 32, 108]}}
# a platform that travels less than this after the kill was already at rest: it had reached
# its lease's end before the next MOV came (a loaded host's stream turns stop-and-go)
REST_UM = 1.0
PHASE_TIMEOUT_S = 90.0
ATTEMPTS = 3  # sessions started per trial: one that ends by itself before its kill is no trial  # a session that never reaches its phase fails the run, it does not hang
REST_TIMEOUT_S = 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=20, help="sessions killed (round-robin)")
    parser.add_argument("--seed", type=int, default=21, help="phases' kill delays")


class MockControl:
    """`rig mock --control-stdin` on ephemeral loopback ports: its endpoints and its controls.

    One question at a time (the bench asks in sequence), so replies come back in order."""

    def __init__(self, tmp: Path, timeout_s: float = 30.0):
        import tomli_w

        self.truth_path = tmp / "truth.h5"
        config = tmp / "mock.toml"
        config.write_text(tomli_w.dumps(LIGHT_OCT))
        self.log_path = tmp / "mock.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in close()
        cmd = [sys.executable, "-m", "rig.cli", "mock", "--host", "127.0.0.1",
               "--hexapod-port", "0", "--no-serial", "--netft-udp-port", "0",
               "--netft-tcp-port", "0", "--netft-http-port", "0", "--oct-port", "0",
               "--control-stdin", "--config", str(config), "--truth", str(self.truth_path)]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True,
            bufsize=1,
        )  # fmt: skip
        self.timeout_s = timeout_s
        self._lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        try:
            ready = self._lines.get(timeout=60)
            if not ready or not ready.startswith("{"):
                raise RuntimeError(f"rig mock did not start: {ready!r}\n{self.log()[-2000:]}")
        except (queue.Empty, RuntimeError):
            self.close()
            raise
        self.endpoints = json.loads(ready)
        self._ids = 0

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def control(self, name: str, **args):
        self._ids += 1
        self.proc.stdin.write(json.dumps({"id": self._ids, "do": name, "args": args}) + "\n")
        self.proc.stdin.flush()
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"rig mock: no answer to {name} in {self.timeout_s} s") from None
            if line is None:
                raise RuntimeError(f"rig mock ended:\n{self.log()[-2000:]}")
            reply = json.loads(line)
            if reply.get("control") == self._ids:
                break
        if not reply["ok"]:
            raise RuntimeError(f"rig mock: {name}: {reply['error']}")
        return reply["value"]

    def pose_at(self, t_ns: int) -> np.ndarray:
        return np.asarray(self.control("hexapod.pose_at", t_ns=int(t_ns)), float)

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()  # --control-stdin: the mock shuts down at EOF
                self.proc.wait(15)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def session_config(path: Path, endpoints: dict) -> Path:
    import tomli_w

    from mocks.rig import config_overrides

    cfg: dict = {}
    for part in (config_overrides(endpoints), SESSION, LIGHT_OCT):
        for section, values in part.items():
            cfg.setdefault(section, {}).update(values)
    path.write_text(tomli_w.dumps(cfg))
    return path


def last_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1][:300] if lines else "(no output)"


def phase_reached(text: str, folder: Path) -> str | None:
    """The latest phase whose marker the session has shown (None before referencing)."""
    reached = None
    for phase, (marker, _) in PHASES.items():
        if (folder / marker).exists() if marker.endswith(".h5") else marker in text:
            reached = phase
    return reached


def at_rest(mock: MockControl, timeout_s: float = REST_TIMEOUT_S) -> tuple[np.ndarray, int]:
    """The true pose once the platform has stopped (two readings 0.2 s apart agree), and when."""
    deadline = time.monotonic() + timeout_s
    last = mock.pose_at(time.monotonic_ns())
    while True:
        time.sleep(0.2)
        t = time.monotonic_ns()
        now = mock.pose_at(t)
        if np.abs(now - last).max() < 1e-6:
            return now, t
        if time.monotonic() > deadline:
            raise RuntimeError(f"the platform still moves {timeout_s:g} s after the kill")
        last = now


class NotKilled(RuntimeError):
    """The session ended by itself before the kill (a refusal at its start, a stop): no trial."""


def trial(mock: MockControl, cfg_path: Path, tmp: Path, sid: str, seed: int, phase: str,
          delay_s: float, geometry) -> dict:  # fmt: skip
    """One session killed `delay_s` into `phase`: what the platform did after."""
    folder = tmp / "runs" / sid
    log = tmp / f"{sid}.log"
    cmd = [sys.executable, "-m", "rig.cli", "session", "--config", str(cfg_path),
           "--duration", f"{DURATION_S:g}", "--experiments", "2", "--out", str(tmp / "runs"),
           "--session-id", sid, "--seed", str(seed), "--quiet"]  # fmt: skip
    marker = PHASES[phase][0]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # its lines reach the log as they are said
    with open(log, "w") as f:
        proc = subprocess.Popen(
            cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
        )
    try:
        deadline = time.monotonic() + PHASE_TIMEOUT_S
        while True:
            text = log.read_text()
            if (folder / marker).exists() if marker.endswith(".h5") else marker in text:
                break
            if proc.poll() is not None:
                raise NotKilled(f"{sid}: ended before {phase!r}: {last_line(text)}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{sid}: no {phase!r} within {PHASE_TIMEOUT_S:g} s")
            time.sleep(0.01)
        time.sleep(delay_s)  # from the marker seen (polled every 10 ms): into the phase
        if proc.poll() is not None:
            raise NotKilled(f"{sid}: ended during {phase!r}: {last_line(log.read_text())}")
        killed_in = phase_reached(log.read_text(), folder)
        t_kill = time.monotonic_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    pose_kill = mock.pose_at(t_kill)
    rest, t_rest = at_rest(mock)
    mock.control("hexapod.drop_clients")  # the dead session's link: the next one connects afresh
    travel = float(np.linalg.norm(geometry.tip(rest) - geometry.tip(pose_kill)))
    return {
        "sid": sid, "phase": phase, "killed_in": killed_in, "delay_s": delay_s,
        "t_kill_ns": t_kill, "t_rest_ns": t_rest, "pose_kill": pose_kill.tolist(),
        "pose_rest": rest.tolist(), "travel_mm": travel,
        "z_change_mm": float(rest[2] - pose_kill[2]),
    }  # fmt: skip


def add_forces(trials: list[dict], truth) -> None:
    """Each trial's true peak tip force |F| from its kill to its rest (the truth file)."""
    t, force = truth["tip/t_ns"], np.linalg.norm(truth["tip/force"], axis=1)
    for tr in trials:
        inside = (t >= tr["t_kill_ns"]) & (t <= tr["t_rest_ns"])
        tr["peak_force_n"] = float(force[inside].max()) if inside.any() else float("nan")
        tr["force_rows"] = int(inside.sum())


def kill_plan(n: int, seed: int) -> list[tuple[str, float]]:
    """(phase, delay into it) of each trial: the phases round-robin, referencing last of each
    round, so that it starts where a kill left the platform (the mock starts at home, where
    FRF has nothing to do)."""
    rng = random.Random(seed)
    names = [*list(PHASES)[1:], "referencing"]
    return [(names[k % len(names)], rng.uniform(0.0, PHASES[names[k % len(names)]][1]))
            for k in range(n)]  # fmt: skip


def run_trials(n: int, seed: int, tmp: Path) -> tuple[list[dict], dict]:
    from mocks.truth import open_truth
    from rig.config import load
    from rig.geometry import ToolGeometry

    plan = kill_plan(n, seed)
    mock = MockControl(tmp)
    try:
        cfg_path = session_config(tmp / "rig.toml", mock.endpoints)
        cfg = load(cfg_path)
        geometry = ToolGeometry(cfg["tool"])
        trials, restarts = [], []
        for k, (phase, delay) in enumerate(plan):
            for attempt in range(ATTEMPTS):
                sid = f"kill-{k:03d}" + (f"-{attempt}" if attempt else "")
                try:
                    trials.append(trial(mock, cfg_path, tmp, sid, k, phase, delay, geometry))
                    break
                except NotKilled as e:
                    restarts.append(str(e))
                    mock.control("hexapod.drop_clients")
            else:
                raise RuntimeError(f"{ATTEMPTS} sessions ended before their kill: {restarts}")
        mock.control("truth.flush")
        add_forces(trials, open_truth(mock.truth_path))
    finally:
        mock.close()
    safety = cfg["safety"]
    context = {
        "lease_mm": float(safety["motion_lease_mm"]),
        "lease_s": float(safety["motion_lease_s"]),
        "max_velocity": float(cfg["hexapod"]["max_velocity"]),
        "approach_speed": float(cfg["session"]["approach_speed"]),
        "load": os.getloadavg()[0],
        "restarts": restarts,
    }
    return trials, context


def phase_lease(phase: str, ctx: dict) -> str:
    """The lease the phase's moves are streamed with (rig.motion.lease_mm at their speed)."""
    from rig.motion import lease_mm

    safety = {"motion_lease_mm": ctx["lease_mm"], "motion_lease_s": ctx["lease_s"]}
    if phase in ("approach", "retract"):  # at hexapod.max_velocity
        return f"{1e3 * lease_mm(safety, ctx['max_velocity']):.0f}"
    if phase == "contact search":
        return f"{1e3 * lease_mm(safety, ctx['approach_speed']):.0f}"
    if phase == "trajectory":
        return "one command period"
    return "-"


def report(trials: list[dict], ctx: dict, seed: int) -> str:
    bound_um = 1e3 * (ctx["lease_mm"] + TOLERANCE_MM)
    lines = [
        f"`rig session` SIGKILLed at a seeded random moment of each phase (seed {seed}, phases "
        "round-robin, delays uniform over a span shorter than the phase), against one "
        "`rig mock --control-stdin` that outlives every session. Travel: the true needle-tip "
        "distance (XYZ) from the pose at the kill to the pose at rest (two readings 0.2 s apart "
        "agree), both from the mock's hexapod; force: the true tip force |F| from the kill to "
        "rest, from the truth file. Settings: approach 1.5 mm above the surface, contact search "
        f"at {ctx['approach_speed']:g} mm/s, {DURATION_S:g} s sine trajectories, retract 10 mm "
        f"at {ctx['max_velocity']:g} mm/s; lease {1e3 * ctx['lease_mm']:.0f} µm or "
        f"{ctx['lease_s']:g} s at the move's speed, the shorter; load average "
        f"{ctx['load']:.1f} at the end.",
        "",
        "| phase | trials | kill delay (s) | median travel (µm) | max travel (µm) | max true tip "
        "force after the kill (N) | at rest at the kill | lease of its moves (µm) | "
        "bound (µm) |",
        "|---|---:|---|---:|---:|---:|---:|---|---|",
    ]
    for phase, (_, span) in PHASES.items():
        got = [t for t in trials if t["phase"] == phase]
        if not got:
            continue
        travel = 1e3 * np.array([t["travel_mm"] for t in got])
        delays = [t["delay_s"] for t in got]
        force = max(t["peak_force_n"] for t in got)
        bound = (
            "none: FRF is the controller's own move home"
            if phase == "referencing"
            else f"{1e3 * ctx['lease_mm']:.0f} (+{1e3 * TOLERANCE_MM:.0f})"
        )
        lines.append(
            f"| {phase} | {len(got)} | {min(delays):.2f}-{max(delays):.2f} of 0-{span:g} | "
            f"{np.median(travel):.1f} | {travel.max():.1f} | {force:.3f} | "
            f"{int((travel < REST_UM).sum())} | {phase_lease(phase, ctx)} | {bound} |"
        )
    lines += [
        "",
        f"At rest at the kill: trials with less than {REST_UM:g} µm of travel after it (the "
        "platform had reached its lease's end before the next MOV came: a late stream stops "
        "the platform, it does not run on).",
    ]
    moving = [t for t in trials if t["phase"] != "referencing"]
    if moving:
        worst = max(moving, key=lambda t: t["travel_mm"])
        verdict = "within" if worst["travel_mm"] * 1e3 <= bound_um else "OVER"
        lines += [
            "",
            f"Largest travel after a kill, referencing excluded: **{1e3 * worst['travel_mm']:.1f}"
            f" µm** ({worst['phase']}, {worst['delay_s']:.2f} s in, {worst['sid']}), {verdict} "
            f"the {bound_um:.0f} µm bound over {len(moving)} trials.",
        ]
    if ctx["restarts"]:
        lines += ["", f"Sessions that ended by themselves before their kill (started again, not "
                  f"counted as trials): {len(ctx['restarts'])}:"]  # fmt: skip
        lines += [f"- {r}" for r in ctx["restarts"]]
    astray = [t for t in trials if t["killed_in"] != t["phase"]]
    if astray:
        lines += ["", "Killed in another phase than planned: " + ", ".join(
            f"{t['sid']} ({t['phase']} -> {t['killed_in']})" for t in astray) + "."]  # fmt: skip
    return "\n".join(lines)


def run(args: argparse.Namespace) -> str:
    if args.trials < 1:
        raise SystemExit(f"rig bench kill: --trials {args.trials}: at least 1")
    with tempfile.TemporaryDirectory(prefix="bench-kill-") as tmp:
        trials, ctx = run_trials(args.trials, args.seed, Path(tmp))
    return report(trials, ctx, args.seed)

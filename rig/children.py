"""Child processes beside a session: the mock rig (`rig mock`), the estimator (`rig serve`) and
the LSL bridge (`rig lsl`, rig session --lsl).

Both go through one helper, `Child`: start the command, wait (bounded) for its JSON ready line
on stdout (the first stdout line that is a JSON object), keep the last lines of its output for
the error message, and stop it with a signal at the end (bounded, then SIGKILL).

    MockChild(config, truth).start() -> the mock rig's endpoints (its ready line)
    EstimatorChild(ckpt, bus_in, bus_out).start() -> the endpoint its estimates are on
    LslChild(bus, estimates, session_id, devices).start() -> its ready line (streams)

A child never outlives its session: the mock rig watches its stdin (the pipe closes when this
process dies, even by kill -9); the estimator and the LSL bridge get SIGTERM from the kernel (Linux
PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

from rig.config import ConfigPaths, config_args
from rig.devices import SessionError

LAYOUTS = ("auto", "split", "estimator", "off")  # [serve] core_layout


def core_layout(cpus=None, mode: str = "auto") -> dict[str, set[int] | None] | None:
    """The cores of a session's estimator, and those the session and its other children keep.

    `split`: the estimator the upper half of the usable cores (the last one of 2 or 3), the
    session, the mock rig and every other child the rest. `estimator`: the estimator its
    cores, everything else unpinned (it may use every core; the scheduler puts it where the
    estimator is not). `auto` (the default): `split` from 4 cores on (a rig PC), nothing pinned
    below: on 2 cores a split leaves the session and the mock rig one core, and a pinned
    estimator cannot leave a core that other work has taken (measured on this shared 2-core
    machine: a pinned estimator got 10 % of its core and estimated 4 % of the volumes).
    `off` or fewer than 2 usable cores: None, nothing pinned. The mode is `[serve] core_layout`.

    Why: unpinned, the estimator's computations of several ms are preempted by every wake-up
    of the receive threads and of the mock's senders (the scheduler favours threads that
    sleep), so an estimate takes several times its compute in a session; on cores of its own
    it runs undisturbed and never delays a receive thread (docs/runtime.md, core layout)."""
    if mode not in LAYOUTS:
        raise ValueError(f"serve.core_layout = {mode!r}: must be one of {', '.join(LAYOUTS)}")
    if mode == "off":
        return None
    if cpus is None:
        if not hasattr(os, "sched_getaffinity"):
            return None
        cpus = os.sched_getaffinity(0)
    cpus = sorted(cpus)
    if len(cpus) < 2:
        return None
    if mode == "auto" and len(cpus) < 4:
        return None
    n_est = max(1, len(cpus) // 2) if len(cpus) >= 4 else 1
    split = mode in ("split", "auto")
    return {"estimator": set(cpus[-n_est:]), "session": set(cpus[:-n_est]) if split else None}


def pin_process(pid: int, cpus: set[int]) -> list[str]:
    """Every thread of process `pid` onto `cpus` (threads it starts later inherit it); the
    failures, as text (a thread that ended meanwhile is none)."""
    failures = []
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError as e:
        return [f"pinning process {pid}: {e}"]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:
            continue
        except OSError as e:
            failures.append(f"pinning thread {tid} of process {pid}: {e}")
    return failures


def parent_death_signal() -> Callable[[], Any] | None:
    """Linux: a preexec hook that has the child sent SIGTERM when this process dies (even by
    kill -9). libc is loaded here, in the parent: between fork and exec the hook only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class Child:
    """A child process that announces itself with one JSON line on stdout."""

    def __init__(
        self,
        name: str,
        cmd: Sequence[str],
        *,
        stdin_pipe: bool = False,
        stop_signal: int = signal.SIGTERM,
        die_with_parent: bool = False,
    ):
        self.name = name
        self.cmd = list(cmd)
        self.stdin_pipe = stdin_pipe
        self.stop_signal = stop_signal
        self.die_with_parent = die_with_parent
        self.env: dict[str, str] | None = None  # None: this process's environment
        self.cpus: set[int] | None = None  # the cores it runs on (None: wherever it may)
        self.proc: subprocess.Popen | None = None
        self.ready: dict | None = None
        self.lines: deque[str] = deque(maxlen=40)  # the last lines of stdout and stderr
        self.failures: list[str] = []
        self._ready = threading.Event()
        self._bad_ready: str | None = None
        self._readers: list[threading.Thread] = []

    def start(self, timeout_s: float) -> dict:
        """Start it and wait up to timeout_s for its ready line; SessionError otherwise."""
        self.proc = subprocess.Popen(
            self.cmd,
            stdin=subprocess.PIPE if self.stdin_pipe else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,  # read by a thread: a pipe nobody reads would block the child
            preexec_fn=self._preexec(),
            env=self.env,
        )
        for stream, ready in ((self.proc.stdout, True), (self.proc.stderr, False)):
            t = threading.Thread(
                target=self._read, args=(stream, ready), name=f"{self.name}-out", daemon=True
            )
            t.start()
            self._readers.append(t)
        waited = 0.0
        while not self._ready.wait(0.1):
            waited += 0.1
            if self.proc.poll() is not None or waited >= timeout_s:
                why = (
                    "exited" if self.proc.poll() is not None else f"no ready line in {timeout_s} s"
                )
                for t in self._readers:
                    t.join(1.0)
                tail = " | ".join(self.lines) or "(no output)"
                self.close()
                raise SessionError(f"{self.name} ({' '.join(self.cmd)}) {why}: {tail}")
        if self._bad_ready is not None:
            self.close()
            raise SessionError(f"{self.name}: its ready line is not JSON: {self._bad_ready!r}")
        return self.ready

    def _preexec(self) -> Callable[[], Any] | None:
        """Between fork and exec: the parent-death signal and the child's cores (`self.cpus`),
        so that every thread it ever starts (torch's pool included) inherits them."""
        death = parent_death_signal() if self.die_with_parent else None
        cpus = self.cpus
        if cpus is None:
            return death

        def hook() -> None:
            if death is not None:
                death()
            os.sched_setaffinity(0, cpus)

        return hook

    def _read(self, stream: IO[bytes], ready_line: bool) -> None:
        for raw in stream:
            line = raw.decode(errors="replace").rstrip()
            if ready_line and not self._ready.is_set() and line.startswith("{"):
                try:
                    value = json.loads(line)
                except json.JSONDecodeError:
                    value = None
                if isinstance(value, dict):
                    self.ready = value
                else:
                    self._bad_ready = line[:200]
                self._ready.set()
                continue
            self.lines.append(line)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def close(self, timeout_s: float = 10.0) -> int | None:
        """Stop it (its stop signal, then SIGKILL after timeout_s); its exit status."""
        p, self.proc = self.proc, None
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(self.stop_signal)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.failures.append(f"{self.name}: no exit {timeout_s:g} s after its signal")
                p.kill()
                p.wait()
        for t in self._readers:
            t.join(2.0)
        for f in (p.stdin, p.stdout, p.stderr):
            if f is None:
                continue
            try:
                f.close()
            except OSError as e:  # counted: a pipe that will not close leaks nothing else
                self.failures.append(f"{self.name}: closing a pipe: {e}")
        return p.returncode


class MockChild(Child):
    """`python -m rig.cli mock` on ephemeral loopback ports; the ready line gives the endpoints."""

    def __init__(self, config_path: ConfigPaths, truth: Path | None, extra: Sequence[str] = ()):
        cmd = [sys.executable, "-m", "rig.cli", "mock", "--host", "127.0.0.1",
               "--hexapod-port", "0", "--no-serial", "--netft-udp-port", "0",
               "--netft-tcp-port", "0", "--netft-http-port", "0", "--oct-port", "0",
               "--exit-on-stdin-eof"]  # fmt: skip
        cmd += config_args(config_path)
        if truth is not None:
            cmd += ["--truth", str(truth)]
        super().__init__("the mock rig", [*cmd, *extra], stdin_pipe=True)

    def start(self, timeout_s: float = 30.0) -> dict:
        return super().start(timeout_s)


class EstimatorChild(Child):
    """`python -m rig.cli serve` beside the session: volumes from `bus_in`, estimates on its own
    endpoint (`bus_out`; port 0 binds an ephemeral one, named in its ready line).

    Its own process, so the estimator's compute never takes the GIL from the receive threads
    that carry the measured-force stop. SIGINT stops it (it prints its final stats, exit 130).
    """

    def __init__(
        self,
        checkpoint: Path,
        bus_in: str,
        bus_out: str,
        config_path: ConfigPaths = None,
        device: str = "cpu",
        extra: Sequence[str] = (),
        core_layout_mode: str = "auto",
    ):
        cmd = [sys.executable, "-m", "rig.cli", "serve", "--checkpoint", str(checkpoint),
               "--bus-in", bus_in, "--bus-out", bus_out, "--device", device, *extra]  # fmt: skip
        cmd += config_args(config_path)
        super().__init__("the estimator", cmd, stop_signal=signal.SIGINT, die_with_parent=True)
        self.endpoint: str | None = None
        try:
            self.layout = core_layout(mode=core_layout_mode) if device == "cpu" else None
        except ValueError as e:
            raise SessionError(f"the estimator: {e}") from None
        self.cpus = None if self.layout is None else self.layout["estimator"]

    def start(self, timeout_s: float = 60.0, others: Sequence[int] = ()) -> str:
        """Start it and wait for its ready line; returns the endpoint it publishes on.

        With a core layout (core_layout) it runs on its own cores; with a split one this
        process (every thread; those started later inherit it) and the processes `others` (the
        mock rig: by default every child of this process started before it) move to the rest.
        """
        keep = None if self.layout is None else self.layout["session"]
        if keep is not None:
            pids = [os.getpid(), *(others or _children_of(os.getpid()))]
            for pid in pids:
                self.failures += pin_process(pid, keep)
        ready = super().start(timeout_s)
        endpoint = ready.get("estimate_endpoint")
        if not isinstance(endpoint, str):
            self.close()
            raise SessionError(f"the estimator's ready line names no estimate_endpoint: {ready}")
        self.endpoint = endpoint
        return endpoint


def _children_of(pid: int) -> list[int]:
    """The running child processes of `pid`, started by any of its threads (Linux /proc; []
    elsewhere)."""
    out: list[int] = []
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(c) for c in f.read().split()]
        except OSError:
            continue
    return out


class LslChild(Child):
    """`python -m rig.cli lsl` beside the session (rig session --lsl): the session's bus and the
    estimates as LSL outlets, the devices' identities (`devices`: "SECTION.FIELD" -> value) in
    every stream's description. Not on the safety path: the session never waits for it after
    its start. SIGTERM stops it (exit 0, its forwarded/dropped line on stderr: `summary`).

    It prints its ready line only once the session's publisher reached it (`--wait-bus`: the
    caller probes the bus meanwhile), so nothing published after `start` is lost to ZeroMQ's
    slow joiner; `wait_inlet_s` also holds it until an LSL inlet (LabRecorder) records
    octforce-events.
    """

    BUS_WAIT_S = 10.0

    def __init__(
        self,
        bus_endpoint: str,
        estimate_endpoint: str,
        session_id: str,
        devices: dict[str, str] | None = None,
        config_path: ConfigPaths = None,
        wait_inlet_s: float | None = None,
    ):
        cmd = [sys.executable, "-m", "rig.cli", "lsl", "--bus", bus_endpoint,
               "--estimates", estimate_endpoint, "--session-id", session_id,
               "--wait-bus", f"{self.BUS_WAIT_S:g}"]  # fmt: skip
        cmd += config_args(config_path)
        if wait_inlet_s is not None:
            cmd += ["--wait-inlet", f"{wait_inlet_s:g}"]
        for key, value in (devices or {}).items():
            cmd += ["--device", f"{key}={value}"]
        super().__init__("the LSL bridge", cmd, die_with_parent=True)
        self.wait_inlet_s = wait_inlet_s

    def start(self, timeout_s: float | None = None) -> dict:
        if timeout_s is None:
            timeout_s = 20.0 + self.BUS_WAIT_S + (self.wait_inlet_s or 0.0)
        return super().start(timeout_s)

    @property
    def summary(self) -> str | None:
        """Its last `rig lsl: forwarded: ...` line (after close), or None."""
        for line in reversed(self.lines):
            if line.startswith("rig lsl: forwarded:"):
                return line
        return None

    def exit_status(self) -> int | None:
        """Its exit status once it has exited by itself, else None (still running)."""
        p = self.proc
        return None if p is None else p.poll()

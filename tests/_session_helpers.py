"""Shared set-up for the session tests: fast approach settings and a one-call session runner."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import tomli_w

from mocks.rig import config_overrides
from rig.session import Session, SessionOptions, make_plans

# the approach starts 0.3 mm above the surface at 1 mm/s: contact in well under a second
FAST = {"session": {"approach_height_mm": 0.3, "approach_speed": 1.0}}
# for tests of something else than the force limit: a limit the phantom never reaches
NO_LIMIT = {"safety": {"force_limit_n": 8.0}}
# for tests of something else than the stale-stream stops (test_safety.py and
# test_session_faults.py test those at the defaults): a shared 2-core machine in a slow spell
# can leave the mock's process seconds behind, and a stale stop would hide what is tested
PATIENT = {"safety": {"wrench_stale_periods": 500, "volume_stale_periods": 60}}
PATIENT_WRENCH = {"safety": {"wrench_stale_periods": 500}}
# a quarter of the default depth (32 x 32 x 108, 221 kB volumes): for session tests of something
# else than the volume's size, so that the mock's renderer and the session's OCT path (a third
# of the mock's CPU and a fifth of the session's at 60 Hz) leave a slow shared 2-core machine the
# headroom it needs; the full size runs in the demo, `rig bench session`, the estimator's session
# tests and the OCT stream tests
LIGHT_OCT = {"oct": {"shape": [32, 32, 108]}}


def believed_truth(cfg=None) -> dict:
    """`[mock]` overrides that make the world's hidden truth what the stack believes (its
    `[tool]`, `[session]` surface and `[oct]` latency): for tests of something else than the
    calibration, which compare the files with the truth within the sensor's noise."""
    from rig.config import load

    cfg = load() if cfg is None else cfg
    t, s = cfg["tool"], cfg["session"]
    return {
        "mock": {
            "tool_mass_kg": t["mass_kg"],
            "tool_com_mm": list(t["com_mm"]),
            "sensor_rotation_deg": list(t["sensor_rotation_deg"]),
            "surface_z_mm": s["surface_z_mm"],
            "surface_tilt_deg": list(s["surface_tilt_deg"]),
            "oct_latency_ns": -cfg["oct"]["latency_offset_ns"],
        }
    }


# the default stack's beliefs as the mock's truth
BELIEVED = believed_truth()


def merged(*parts: dict) -> dict:
    out: dict = {}
    for p in parts:
        for section, values in p.items():
            out.setdefault(section, {}).update(values)
    return out


def run_session(
    rig, out: Path, *, duration_s: float, seed: int = 7, overrides: dict | None = None,
    experiments: int = 1, trajectory: str = "sine", on_start=None, clear_stops_as=None,
    **session_kw,
) -> Session:  # fmt: skip
    cfg = rig.config()
    if overrides:
        cfg = cfg.replace(**overrides)
    opts = SessionOptions(
        experiments=experiments, trajectory=trajectory, duration_s=duration_s, seed=seed
    )
    plans = make_plans(cfg, opts)
    s = Session(
        cfg,
        plans,
        out,
        out.name,
        quiet=True,
        on_experiment_start=on_start,
        clear_stops_as=clear_stops_as,
        **session_kw,
    )
    s.run()
    return s


def later(delay_s: float, fn) -> threading.Timer:
    t = threading.Timer(delay_s, fn)
    t.daemon = True
    t.start()
    return t


def when(condition, fn, timeout_s: float = 30.0, poll_s: float = 0.01) -> threading.Thread:
    """Call fn once condition() holds (polled): a fault injected after so many records, not after
    so many seconds, which a slow machine fills with fewer."""

    def watch() -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                fn()
                return
            time.sleep(poll_s)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


def written(session, stream: str = "volume") -> int:
    """Records of a stream the open experiment's recorder has written so far (0 between)."""
    rec = session.fanout.recorder if session.fanout is not None else None
    return 0 if rec is None else rec.counters[stream]["written"]


def write_config(path: Path, endpoints: dict, *extra: dict) -> Path:
    path.write_text(tomli_w.dumps(merged(config_overrides(endpoints), FAST, *extra)))
    return path


def interp_rows(t_query: np.ndarray, t: np.ndarray, rows: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t_query, t, rows[:, j]) for j in range(rows.shape[1])])


class ChildMockRig:
    """The default mock rig in its own process (what `rig session --mock` runs), with a truth
    file (whose hidden truth is, unless `mock` says otherwise, what the stack believes); the same faces as MockRig that the tests use (config(), cfg, truth_path, close()).

    Real devices do not share the session's interpreter: an in-process mock competes for the GIL
    with the session's receive threads and sends late, which would measure the mock, not the
    stack. The synchronisation assertions therefore run against this one.
    """

    def __init__(self, tmp_dir: Path, mock: dict | None = None, shared: dict | None = None):
        """`mock`: `[mock]` overrides (default: the truth is what the stack believes); `shared`:
        overrides of sections both the mock and the stack read (`[oct]`, `[ftsensor]`, `[tool]`)."""
        from rig.children import MockChild
        from rig.config import load

        self.truth_path = Path(tmp_dir) / "truth.h5"
        self.cfg = load(overrides=shared)
        values = BELIEVED["mock"] if mock is None else mock
        config = Path(tmp_dir) / "mock.toml"
        config.write_text(tomli_w.dumps({**(shared or {}), "mock": values}))
        self._child = MockChild(config, self.truth_path)
        self.endpoints = self._child.start()

    def config(self):
        from mocks.rig import config_overrides

        return self.cfg.replace(**config_overrides(self.endpoints))

    def close(self) -> None:
        self._child.close()


class _Remote:
    """One device of a ControlledMockRig: its controls as methods."""

    def __init__(self, rig: ControlledMockRig, device: str):
        self._rig, self._device = rig, device

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda **args: self._rig.control(f"{self._device}.{name}", **args)


class _RemoteHexapod(_Remote):
    def pose_at(self, t_ns: int) -> np.ndarray:
        return np.asarray(self._rig.control("hexapod.pose_at", t_ns=int(t_ns)), float)

    @property
    def command_log(self) -> list[tuple[int, str]]:
        return [(int(t), str(c)) for t, c in self._rig.control("hexapod.command_log")]


class ControlledMockRig:
    """The mock rig in its own process (`rig mock --control-stdin`) with the faces of the
    in-process MockRig that the session tests use: `config()`, `endpoints`, `truth_path`,
    `hexapod.pose_at / .command_log / .drop_clients()`, `netft.set_faults()`, `oct.close()`,
    `world.tip_force_at()`, `truth.flush()`.

    In the session's interpreter the mock's 500 Hz and 60 Hz threads take the GIL from the
    session's receive threads (together more than one core in a slow spell of a shared machine);
    in a process of its own the mock competes for a core, as real devices do not at all."""

    def __init__(self, tmp_dir: Path, overrides: dict | None = None, timeout_s: float = 60.0):
        from rig.config import load

        tmp_dir = Path(tmp_dir)
        self.truth_path = tmp_dir / "truth.h5"
        self.cfg = load(overrides=overrides)
        config = tmp_dir / "mock-rig.toml"
        config.write_text(tomli_w.dumps(dict(overrides or {})))
        self._stderr = open(tmp_dir / "mock-rig.log", "w")  # noqa: SIM115 - closed in close()
        cmd = [sys.executable, "-m", "rig.cli", "mock", "--host", "127.0.0.1",
               "--hexapod-port", "0", "--no-serial", "--netft-udp-port", "0",
               "--netft-tcp-port", "0", "--netft-http-port", "0", "--oct-port", "0",
               "--control-stdin", "--config", str(config), "--truth", str(self.truth_path)]  # fmt: skip
        self._proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
            bufsize=1,
        )  # fmt: skip
        self._replies: dict[int, dict] = {}
        self._cond = threading.Condition()
        self._write = threading.Lock()
        self._ids = itertools.count()
        ready = self._proc.stdout.readline()  # the ready line comes first, alone
        if not ready.startswith("{"):
            self.close()
            raise RuntimeError(f"rig mock did not start: {ready!r} {self.log()[-2000:]}")
        self.endpoints = json.loads(ready)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.timeout_s = timeout_s
        self.hexapod = _RemoteHexapod(self, "hexapod")
        self.netft = _Remote(self, "netft")
        self.oct = _Remote(self, "oct")
        self.truth = _Remote(self, "truth")
        self.world = _Remote(self, "world")

    def _read(self) -> None:
        for line in self._proc.stdout:
            try:
                reply = json.loads(line)
            except json.JSONDecodeError:
                continue
            with self._cond:
                self._replies[reply.get("control")] = reply
                self._cond.notify_all()

    def control(self, name: str, **args):
        ident = next(self._ids)
        with self._write:
            self._proc.stdin.write(json.dumps({"id": ident, "do": name, "args": args}) + "\n")
            self._proc.stdin.flush()
        with self._cond:
            if not self._cond.wait_for(lambda: ident in self._replies, self.timeout_s):
                raise RuntimeError(f"rig mock: no answer to {name} in {self.timeout_s} s")
            reply = self._replies.pop(ident)
        if not reply["ok"]:
            raise RuntimeError(f"rig mock: {name}: {reply['error']}")
        return reply["value"]

    def config(self):
        return self.cfg.replace(**config_overrides(self.endpoints))

    def log(self) -> str:
        self._stderr.flush()
        return Path(self._stderr.name).read_text()

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdin.close()  # --control-stdin: the mock shuts down at EOF
            try:
                self._proc.wait(15)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._stderr.close()

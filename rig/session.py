"""An acquisition session: connect, reference, tare, find contact, then N recorded experiments.

The paper's protocol on the rig (or on the mock rig): the hexapod pushes the needle along its
axis into the phantom while the OCT streams volumes and the force sensor streams wrenches; every
experiment gets a new motion, tool orientation and region-of-interest offset, and goes to its own
HDF5 file through the recorder. `Session` composes the parts, each usable on its own:

    rig.devices.RigDevices        the three devices, opened, identified, counted, closed
    rig.protection.SafetyPath     latch, force monitor, watchdogs, estimate monitor
    rig.fanout.StreamFanout       the streams to the recorder, the bus and the rate counters
    rig.procedure.Procedure       reference, approach, tare, contact, one experiment, retract
    rig.console                   progress bars, the summary, the terminal operator prompt
    rig.children                  the mock rig and the estimator in child processes

    Session(cfg, plans, out_dir, session_id, ...).run() -> list[ExperimentResult]
    rig.commands.session.run_session(SessionOptions) -> exit status   (what `rig session` runs)
"""

from __future__ import annotations

import datetime as _dt
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console

import rig
from rig import bus, safety
from rig.children import EstimatorChild, MockChild
from rig.config import Config, ConfigError, ConfigPaths, load
from rig.console import Decide, named_operator, never_clear, summary_table
from rig.devices import DeviceLost, RigDevices, SessionError
from rig.fanout import StreamFanout
from rig.geometry import ToolGeometry, rotation
from rig.plan import ExperimentPlan, plan_experiments, to_max_depth
from rig.procedure import (
    ExperimentResult,
    Procedure,
    Tripped,
    check_space,
    describe,
    disk_plan,
)
from rig.protection import SafetyPath
from rig.signal_stop import SessionSignal, deferred

__all__ = [
    "DeviceLost", "EstimatorChild", "ExperimentResult", "MockChild", "Session", "SessionError",
    "SessionIdError", "SessionOptions", "ToolGeometry", "check_session_id", "load_config",
    "make_plans", "rotation", "session_id_now", "summary_table",
]  # fmt: skip


@dataclass
class SessionOptions:
    config_path: ConfigPaths = None  # one --config, several (merged in order), or none
    mock: bool = False
    experiments: int = 1
    trajectory: str = "sine"
    duration_s: float = 10.0
    force_limit_n: float | None = None
    out: Path = Path("runs")
    seed: int | None = None
    truth: Path | None = None
    plot: bool = False
    display: bool = False
    session_id: str | None = None
    quiet: bool = False
    overrides: dict | None = None  # config overrides (tests)
    clear_stops_as: str | None = None  # an operator who clears every latch in advance
    mock_args: list[str] = field(default_factory=list)  # extra `rig mock` arguments
    estimate: Path | None = None  # checkpoint: run `rig serve` beside the session
    estimate_device: str = "cpu"
    no_sensor: bool = False  # session.force_sensor = false: estimates alone protect the tissue
    demo_stop: bool = False  # with mock: the last experiment to depth_max_mm, past the limit
    lsl: bool = False  # run `rig lsl` beside the session (its bus as LSL outlets)
    lsl_wait_s: float | None = None  # with lsl: wait for an LSL inlet before any motion
    calibrate: tuple[str, ...] = ()  # rig.calibrate steps before the first experiment
    first_index: int = 0  # --resume: the first experiment's number (after the earlier run's)


class Session:
    """One session on one rig; `run()` does everything and always leaves the hexapod stopped
    or retracted and every file closed with its status.

    `decide(trip) -> operator name | None` answers a stop (default: nobody clears it);
    `clear_stops_as=NAME` is `decide` clearing on behalf of NAME."""

    def __init__(
        self,
        cfg: Config,
        plans: list[ExperimentPlan],
        out_dir: Path,
        session_id: str,
        *,
        console: Console | None = None,
        quiet: bool = False,
        publisher: bus.Publisher | None = None,
        clear_stops_as: str | None = None,
        decide: Decide | None = None,
        on_experiment_start: Callable[[Session, ExperimentPlan], Any] | None = None,
        software_version: str | None = None,
        listen_bus: bool = False,
        require_estimates: bool | None = None,
        estimator_info: dict | None = None,
        on_connected: Callable[[Session], Any] | None = None,
        calibrate: Sequence[str] = (),
    ):
        self.cfg = cfg
        self.plans = plans
        self.out_dir = Path(out_dir)
        self.session_id = session_id
        self.console = console
        self.quiet = quiet
        self.publisher = publisher
        self.clear_stops_as = clear_stops_as
        if clear_stops_as is not None:
            decide = named_operator(clear_stops_as)
        self.decide: Decide = decide or never_clear
        self.on_experiment_start = on_experiment_start
        # after the devices are open and identified, before the `identity` event and any motion
        # (rig session --lsl starts its bridge here, with the devices' identities)
        self.on_connected = on_connected
        self.calibrate = tuple(calibrate)
        self.listen_bus = listen_bus
        s = cfg["safety"]
        self.has_sensor = bool(cfg["session"]["force_sensor"])
        # an estimator is expected: limits trip on its estimates, and nothing moves before the first
        self.require_estimates = (
            bool(s["estimate_stop"]) if require_estimates is None else bool(require_estimates)
        )
        self.estimator_info = dict(estimator_info or {})
        if self.require_estimates and not listen_bus:
            raise SessionError(
                "estimates are required (safety.estimate_stop or --estimate) but the session "
                "does not listen on the bus for them (listen_bus=False)"
            )
        if not self.has_sensor and not s["estimate_stop"]:
            raise SessionError(
                "session.force_sensor = false needs safety.estimate_stop = true: without a force "
                "sensor, estimates are the only protection"
            )
        self.software_version = software_version or getattr(rig, "__version__", "0")
        self.fanout = StreamFanout(publisher)
        self.devices: RigDevices | None = None
        self.safety: SafetyPath | None = None
        self.procedure: Procedure | None = None
        self.results: list[ExperimentResult] = []
        self._failure: str | None = None
        self._interrupted = False
        self._plan_now: ExperimentPlan | None = None  # the experiment the loop is in
        self.utc_start = _dt.datetime.now(_dt.UTC).isoformat()

    # ------------------------------------------------------------------ the parts, as the tests see them
    @property
    def hexapod(self):
        return self.devices.hexapod if self.devices else None

    @property
    def sensor(self):
        return self.devices.sensor if self.devices else None

    @property
    def grabber(self):
        return self.devices.oct if self.devices else None

    @property
    def latch(self) -> safety.StopLatch | None:
        return self.safety.latch if self.safety else None

    @property
    def monitor(self) -> safety.ForceLimitMonitor | None:
        return self.safety.monitor if self.safety else None

    @property
    def watchdog(self) -> safety.Watchdog | None:
        return self.safety.watchdog if self.safety else None

    @property
    def estimates(self) -> safety.EstimateMonitor | None:
        return self.safety.estimates if self.safety else None

    @property
    def failure(self) -> str | None:
        """The device failure that ended the session."""
        return self._failure or (self.procedure.failure if self.procedure else None)

    @property
    def interrupted(self) -> bool:
        return self._interrupted or bool(self.procedure and self.procedure.interrupted)

    @property
    def failures(self) -> list[str]:
        """What failed without stopping the session (counted, reported in the summary)."""
        out = list(self.fanout.failures)
        if self.fanout.image_errors:
            out.append(f"display images: {self.fanout.image_errors} not made (last: "
                       f"{self.fanout.last_image_error!r})")  # fmt: skip
        if self.devices is not None:
            out += self.devices.failures
        return out

    def stop_for_signal(self, name: str) -> None:
        """A signal's stop, from the signal watcher's thread: the latch's trip (#24 first, then
        the stop event in the file), or #24 again when the latch is already set, or #24 alone
        while the safety path is not assembled yet. Before the hexapod is open nothing moves."""
        if self.latch is not None:
            if self.latch.trip(*safety.signal_trip(name)):
                return
        if self.hexapod is not None:
            self.hexapod.stop_now()

    # ------------------------------------------------------------------ output
    def say(self, text: str) -> None:
        if self.console is not None:
            self.console.print(text)
        elif not self.quiet:
            print(text, flush=True)

    def event(self, kind: str, detail: str) -> None:
        """An event in the current file (if any) and on the bus."""
        self.fanout.event(kind, detail)

    # ------------------------------------------------------------------ connect
    def connect(self) -> None:
        cfg, fan = self.cfg, self.fanout
        if not self.has_sensor:
            self.say(
                "force sensor: none (session.force_sensor = false): no wrench stream, no labels; "
                "protected by the estimator alone"
            )
        self.devices = devices = RigDevices.open(cfg, force_sensor=self.has_sensor, log=self.say)
        self.safety = SafetyPath.assemble(
            cfg, devices, on_trip=fan.on_trip, on_clear=fan.on_clear, downstream=fan.on_wrench,
            on_estimate=fan.on_estimate, require_estimates=self.require_estimates, log=self.say,
        )  # fmt: skip
        fan.attach(devices)
        start = self.on_experiment_start
        self.procedure = Procedure(
            cfg, devices, self.safety, fan, self.out_dir, self.session_id,
            software_version=self.software_version, estimator_info=self.estimator_info,
            say=self.say, on_experiment_start=None if start is None else lambda p: start(self, p),
        )  # fmt: skip
        devices.start()
        if self.listen_bus:
            self.safety.listen_bus(
                cfg["bus"]["estimate_endpoint"], getattr(self.publisher, "src", None)
            )
        if self.on_connected is not None:
            self.on_connected(self)
        self.procedure.publish_session_markers()
        self.fanout.wait_streams(5.0, wrench=self.has_sensor)
        if self.require_estimates:
            self._wait_estimates(float(cfg["session"]["estimate_wait_s"]))
        self.safety.arm()

    def _wait_estimates(self, timeout_s: float) -> None:
        """Nothing moves under estimate-based protection before the estimator is streaming."""
        ep = self.cfg["bus"]["estimate_endpoint"]
        self.say(f"estimator: waiting for the first estimate on {ep}")
        est = self.safety.estimates
        if not est.first.wait(timeout_s):
            raise DeviceLost(
                f"estimator: no estimate on {ep} within session.estimate_wait_s = {timeout_s:g} s "
                f"(estimates are required: safety.estimate_stop or --estimate)"
            )
        h = est.last or {}
        self.estimator_info.setdefault("model", h.get("model"))
        self.estimator_info.setdefault("horizon", h.get("horizon"))
        self.estimator_info.setdefault("endpoint", ep)
        s = self.cfg["safety"]
        self.say(
            f"estimator: {h.get('model')} (horizon {h.get('horizon')}) streaming; limits "
            f"estimate {s['estimate_limit_n']:g} N, predicted {s['predict_limit_n']:g} N"
            + ("; stale stream stops" if s["estimate_stop"] else "")
        )

    # ------------------------------------------------------------------ the whole run
    def run(self, progress_factory: Callable[[ExperimentPlan], Any] | None = None):
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if self.plans:  # the first experiment must fit before anything connects
            self.say(disk_plan(self.cfg, self.plans, self.has_sensor))
            try:
                check_space(self.cfg, self.out_dir, self.plans[0], self.has_sensor)
            except SessionError as e:
                self._failure = str(e)
                raise
        try:
            self.connect()
            proc = self.procedure
            if self.calibrate:  # before the first experiment, on the armed safety path
                from rig.calibrate.steps import run_calibrations

                self.say(f"calibrating: {', '.join(self.calibrate)}")
                self.cfg, cal = run_calibrations(
                    self.cfg, self.devices, self.safety, self.calibrate, self.say, self.fanout
                )
                proc.reconfigure(self.cfg, cal["attrs"])
                from rig.calibrate.report import calibration_lines

                for line in calibration_lines(cal["attrs"]):  # what each file will store
                    self.say(f"{line}; applied, and stored in each experiment file")
            try:
                proc.prepare(reference=not self.calibrate)  # a calibration has just referenced
            except Tripped:  # a stop while preparing: the first experiment is stopped by it
                pass
            for plan in self.plans:
                self._plan_now = plan
                self.say(f"experiment {plan.index}: {describe(plan)}")
                progress = progress_factory(plan) if progress_factory else None
                try:
                    if not proc.prepared:  # once the stop is cleared: the preparation again
                        proc.prepare(reference=True)
                    result = proc.run_experiment(plan, progress)
                except Tripped:
                    result = ExperimentResult(plan.index, None, proc.stopped_status(), plan=plan)
                    proc.finish(result, result.status)
                finally:
                    if progress is not None and hasattr(progress, "close"):
                        progress.close()
                self.results.append(result)
                self._publish_end(result)
                if not proc.after(self.decide):
                    break
        except KeyboardInterrupt as e:
            self._interrupted = True
            name = e.name if isinstance(e, SessionSignal) else "SIGINT"
            if self.latch is not None:
                self.latch.trip(*safety.signal_trip(name))
            self._abort_open((self.latch and self.latch.status) or "stopped: operator")
            self._list_not_run()
        except Exception as e:
            self._failure = self.failure or f"{type(e).__name__}: {e}"
            if self.latch is not None:
                self.latch.trip(safety.HEXAPOD_ERROR if _is_hexapod(e) else "session error", str(e))
            self._abort_open(f"aborted: {self.failure}")
            self._list_not_run()
            raise
        else:
            self._list_not_run()
        finally:
            self.close()
        return self.results

    def _list_not_run(self) -> None:
        """Every planned experiment has a result: those the session never began are "not run",
        however it ended (a stop the operator did not clear, a signal, an error). A session that
        ended before its first experiment lists none: it says why it never began instead."""
        if not self.results:
            return
        done = {r.index for r in self.results}
        for p in self.plans:
            if p.index not in done:
                self.results.append(ExperimentResult(p.index, None, "not run", plan=p))

    def _abort_open(self, status: str) -> None:
        proc = self.procedure
        if proc is not None and proc.recording:
            path = getattr(getattr(self.fanout.recorder, "writer", None), "path", None)
            plan = self._plan_now
            index = plan.index if plan is not None else len(self.results)
            result = ExperimentResult(index, path, status, plan=plan)
            proc.finish(result, status)
            self.results.append(result)
            self._publish_end(result, path)

    def _publish_end(self, result: ExperimentResult, path: Path | None = None) -> None:
        """The `end` event on the bus, once the experiment's file is closed with its status."""
        path = result.path if path is None else path
        where = f" -> {path}" if path is not None else ""
        self.fanout.publish_event("end", f"experiment {result.index}: {result.status}{where}")

    def close(self) -> None:
        with deferred():  # a signal now is raised once the devices are closed
            if self.safety is not None:
                self.safety.close()
            if self.devices is not None:
                self.devices.close()


def _is_hexapod(e: BaseException) -> bool:
    return type(e).__module__.startswith("drivers.hexapod")


# --- options, plans, ids (what `rig session` refuses before anything connects) -------------------


def session_id_now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")


class SessionIdError(ValueError):
    """A --session-id that is no plain folder name (it could write outside --out)."""

    exit_code = 2  # rig.cli: a usage error, refused before anything connects


def check_session_id(session_id: str) -> str:
    if session_id in (".", "..") or not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", session_id):
        raise SessionIdError(
            f"--session-id {session_id!r}: must be a plain folder name under --out (1 to 64 "
            "letters, digits, '-', '_' or '.'; not '.' or '..')"
        )
    return session_id


def load_config(opts: SessionOptions):
    """The merged, validated config (refused here, before anything connects)."""
    overrides: dict = {}
    for section, values in (opts.overrides or {}).items():
        overrides.setdefault(section, {}).update(values)
    if opts.force_limit_n is not None:
        overrides.setdefault("safety", {})["force_limit_n"] = float(opts.force_limit_n)
    if opts.no_sensor:
        overrides.setdefault("session", {})["force_sensor"] = False
    if opts.session_id is not None:
        check_session_id(opts.session_id)
    if opts.demo_stop and not opts.mock:
        raise ValueError("--demo-stop needs --mock (it pushes past the limit of the mock phantom)")
    cfg = load(opts.config_path, overrides or None)
    if not cfg["session"]["force_sensor"] and opts.estimate is None:
        raise ConfigError(
            "session.force_sensor",
            False,
            "a session without a force sensor needs its estimator: rig session --estimate ckpt.pt",
        )
    if opts.estimate is not None and not Path(opts.estimate).is_file():
        raise ValueError(f"--estimate {str(opts.estimate)!r}: no such checkpoint file")
    return cfg


def make_plans(cfg: Config, opts: SessionOptions) -> list[ExperimentPlan]:
    """Every experiment's parameters (rig.plan); with `demo_stop` the last one is driven to
    session.depth_max_mm at the fastest allowed sine (the mock phantom passes the limit)."""
    hx = cfg["hexapod"]
    seed = opts.seed if opts.seed is not None else int(time.time())
    first = int(opts.first_index)  # a resumed session: the longer session's later draws
    plans = plan_experiments(
        cfg["session"],
        first + opts.experiments,
        opts.trajectory,
        opts.duration_s,
        seed,
        hx["max_velocity"],
        hx["max_acceleration"],
        hx["command_rate_hz"],
    )[first:]
    if opts.demo_stop:
        plans[-1] = to_max_depth(plans[-1], cfg["session"], hx)
    return plans

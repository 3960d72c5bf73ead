"""`rig session`: an acquisition session (connect, reference, tare, find contact, N experiments).

`run_session(opts)` is the whole command: the mock rig (`--mock`), the estimator (`--estimate`)
and the LSL bridge (`--lsl`, started once the devices are identified, before any motion) in child
processes (rig.children), the bus publisher, the display (`--display`), the Session
(rig.session: devices, safety path, fan-out, procedure), then the summary (rig.console).

Exit status: 0 when every experiment completed or was stopped by the safety path as designed
(the stop is the feature working), 1 when a device failed and the session aborted, 2 for a
configuration refused before any motion, 3 for an output folder (or truth file) that cannot be
written or a missing --estimate checkpoint, 4 for an LSL bridge (--lsl) that did not start
(refused before any motion), 130 when the operator pressed Ctrl-C. The 2 and 3
refusals come before anything connects, binds or is written (one line on stderr, see rig/cli.py).
"""

from __future__ import annotations

import argparse
import errno
import json
import signal
import sys
import threading
from pathlib import Path

from rich.console import Console

from rig import bus
from rig.children import EstimatorChild, LslChild, MockChild
from rig.cli import UsageError
from rig.commands.checks import (
    check_run_size,
    check_session_folder,
    writable_file,
    writable_folder,
)
from rig.config import ConfigError
from rig.console import (
    PlainProgress,
    Progress,
    named_operator,
    report_failures,
    report_limit,
    report_sensor_link,
    summary_table,
    terminal_operator,
)
from rig.devices import RigDevices, SessionError
from rig.plan import ExperimentPlan
from rig.procedure import ExperimentResult
from rig.session import Session, SessionOptions, load_config, make_plans, session_id_now
from rig.signal_stop import SignalStop, deferred


class LslStartError(SessionError):
    """`rig lsl` (--lsl) did not start: the session refuses before any motion (exit 4)."""

    exit_code = 4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    add_config_option(parser)
    parser.add_argument(
        "--mock",
        action="store_true",
        help="start the whole mock rig in a child process on ephemeral ports and use it",
    )
    parser.add_argument(
        "--demo-stop",
        action="store_true",
        help="with --mock: drive the last experiment to session.depth_max_mm at the fastest "
        "allowed sine, past the mock phantom's force limit, to show the threshold stop "
        "(make demo)",
    )
    parser.add_argument("--experiments", type=int, default=1, metavar="N")
    parser.add_argument("--trajectory", choices=("sine", "spline"), default="sine")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="per experiment")
    parser.add_argument(
        "--force-limit", type=float, metavar="N", help="measured tip force limit (safety)"
    )
    parser.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR")
    parser.add_argument("--seed", type=int, default=None, help="experiment parameter draws")
    parser.add_argument("--truth", type=Path, help="with --mock: the mock rig's truth file")
    parser.add_argument("--plot", action="store_true", help="plot the first experiment")
    parser.add_argument("--display", action="store_true", help="serve the live display")
    parser.add_argument(
        "--session-id", help="folder name under DIR (default: UTC time of the start)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the experiment files of an earlier run with the same --session-id",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the experiment files of an earlier run with the same --session-id and add "
        "--experiments more, numbered after them (with the same --seed, the draws the longer "
        "session would have made)",
    )
    parser.add_argument(
        "--estimate",
        type=Path,
        metavar="CKPT",
        help="run the live estimator (rig serve) on this checkpoint beside the session: "
        "estimates recorded in /estimate, limits [safety] estimate_limit_n, predict_limit_n",
    )
    parser.add_argument(
        "--estimate-device", default="cpu", help="torch device of the estimator (cpu, cuda)"
    )
    parser.add_argument(
        "--lsl",
        action="store_true",
        help="run rig lsl beside the session: its bus and estimates as Lab Streaming Layer "
        "outlets with the devices' identities (docs/lsl.md; extra 'lsl'); not on the safety path",
    )
    parser.add_argument(
        "--lsl-wait",
        type=float,
        metavar="S",
        help="with --lsl: before any motion, wait up to S s for an LSL inlet (LabRecorder) "
        "recording octforce-events, then go on",
    )
    parser.add_argument(
        "--calibrate",
        metavar="WHAT",
        help="before the first experiment: calibrate, in this order, any of tool,surface,latency "
        "(comma-separated; docs/calibration.md); the results apply to this session and are "
        "stored in each experiment file",
    )
    parser.add_argument(
        "--no-sensor",
        action="store_true",
        help="no force sensor (session.force_sensor = false): needs --estimate and "
        "[safety] estimate_stop = true",
    )


def run(args: argparse.Namespace) -> int:
    check_run_size(args.experiments, args.duration)
    first_index = check_session_folder(
        args.out, args.session_id, args.overwrite, args.resume, args.experiments
    )
    if args.truth is not None and not args.mock:
        raise UsageError("--truth needs --mock (a real rig has no truth file)")
    if args.demo_stop and not args.mock:
        raise UsageError("--demo-stop needs --mock (it pushes past the mock phantom's limit)")
    if args.lsl_wait is not None and not args.lsl:
        raise UsageError("--lsl-wait needs --lsl")
    if args.lsl_wait is not None and not 0 <= args.lsl_wait <= 3600:
        raise UsageError(f"--lsl-wait {args.lsl_wait:g}: must be between 0 and 3600 s")
    calibrate = tuple(w.strip() for w in (args.calibrate or "").split(",") if w.strip())
    if calibrate:
        from rig.calibrate.steps import KINDS

        bad = [w for w in calibrate if w not in KINDS]
        if bad:
            raise UsageError(
                f"--calibrate {args.calibrate}: {bad} unknown; choose from {list(KINDS)}"
            )
        if args.no_sensor:
            raise UsageError("--calibrate needs the force sensor (not with --no-sensor)")
    if args.lsl:
        from rig.lsl import import_pylsl

        import_pylsl()  # the missing 'lsl' extra: exit 2, before anything connects
    opts = SessionOptions(
        config_path=args.config,
        mock=args.mock,
        experiments=args.experiments,
        trajectory=args.trajectory,
        duration_s=args.duration,
        force_limit_n=args.force_limit,
        out=args.out,
        seed=args.seed,
        truth=args.truth,
        plot=args.plot,
        display=args.display,
        session_id=args.session_id,
        quiet=args.quiet,
        estimate=args.estimate,
        estimate_device=args.estimate_device,
        no_sensor=args.no_sensor,
        demo_stop=args.demo_stop,
        lsl=args.lsl,
        lsl_wait_s=args.lsl_wait,
        calibrate=calibrate,
        first_index=first_index,
    )
    # refused here, before anything connects, binds or is written: one line on stderr
    if args.estimate is not None and not args.estimate.is_file():
        raise FileNotFoundError(
            errno.ENOENT, "no such checkpoint file (--estimate)", str(args.estimate)
        )
    load_config(opts)  # a configuration error first (exit 2), then what is wrong with a file
    if args.estimate is not None:
        from inference.archive import check_archive  # no torch here: the estimator's child loads it

        # an image or a bomb is exit 3 here, not a session that starts and aborts
        check_archive(args.estimate, require_pickle=True)
    writable_folder(args.out, "--out")
    if args.truth is not None:
        writable_file(args.truth, "--truth")
    return run_session(opts)


# --- the whole command ----------------------------------------------------------------------------


def _start_control(console: Console):
    """The control endpoint the display page sends STOP to (rig.control), or None: started for
    every session, so that a `rig display` started later can stop it too."""
    from rig.control import ControlEndpoint

    try:
        control = ControlEndpoint().start()
    except OSError as e:  # logged: the terminal and the other stops remain
        console.print(f"control: not started ({e})", markup=False)
        return None
    console.print(
        f"control: {control.url} (STOP from a display: rig display --control '{control.link}')",
        markup=False,
    )
    return control


def _start_display(console: Console, cfg, publisher: bus.Publisher, control=None):
    """The live display on the session's bus, or None: a viewer never keeps a session from
    running (its failure is one line). With `control` its page's link carries the endpoint and
    token of the STOP button."""
    from rig.display import DisplayServer  # the web server: only with --display

    d, sf = cfg["display"], cfg["safety"]
    display = DisplayServer(
        bus=publisher.endpoint,
        estimates=cfg["bus"]["estimate_endpoint"],
        host=d["host"],
        port=d["port"],
        force_limit=sf["force_limit_n"],
        estimate_limit=sf["estimate_limit_n"],
        predict_limit=sf["predict_limit_n"],
        window_s=d["window_s"],
        update_hz=d["update_hz"],
        oct_rate_hz=cfg["oct"]["rate_hz"],
    )
    try:
        url = display.start()
    except Exception as e:  # logged: the session runs without its viewer
        console.print(f"display: not started ({e})", markup=False)
        return None
    if control is not None:
        control.allow_display_port(getattr(display, "bound_port", None) or d["port"])
        url = f"{url}#{control.fragment}"
    console.print(f"display: {url}", markup=False)
    return display


def lsl_devices(cfg, devices: RigDevices) -> dict[str, str]:
    """The `--device` values for `rig lsl`: the hexapod's `*IDN?` answer, where the force
    sensor's calibration came from, the OCT stream's URL."""
    out: dict[str, str] = {}
    try:
        idn = devices.identity().get("hexapod", {}).get("idn")
    except Exception:  # an identity that cannot be read leaves the config's fields
        idn = None
    if idn:
        out["hexapod.idn"] = str(idn).strip()
    if devices.sensor is not None:
        source = getattr(getattr(devices.sensor, "calibration", None), "source", None)
        out["ftsensor.calibration"] = str(source or cfg["ftsensor"]["calibration"])
    out["oct.url"] = str(cfg["oct"]["url"])
    return out


class _LslBeside:
    """`rig lsl` as a child beside the session (--lsl): started once the devices are open (with
    their identities), watched (its death is reported, never a stop: LSL is not on the safety
    path), stopped at the end with its summary line kept."""

    def __init__(self, console: Console, opts: SessionOptions, session_id: str,
                 failures: list[str]):  # fmt: skip
        self.console = console
        self.opts = opts
        self.session_id = session_id
        self.failures = failures
        self.child: LslChild | None = None
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None

    def start(self, session: Session, publisher: bus.Publisher | None) -> None:
        """Session.on_connected: SessionError (LslStartError) when it does not start."""
        if publisher is None:
            raise LslStartError("--lsl: the LSL bridge needs the session's bus, which is not up")
        cfg = session.cfg
        child = LslChild(
            publisher.endpoint, cfg["bus"]["estimate_endpoint"], self.session_id,
            lsl_devices(cfg, session.devices), self.opts.config_path, self.opts.lsl_wait_s,
        )  # fmt: skip
        wait = f"; waiting up to {self.opts.lsl_wait_s:g} s for an LSL inlet" if (
            self.opts.lsl_wait_s) else ""  # fmt: skip
        self.console.print(f"lsl: starting rig lsl on {publisher.endpoint}{wait}", markup=False)
        probing = threading.Event()

        def probe() -> None:  # until its subscribers have seen the bus (rig lsl --wait-bus)
            while not probing.wait(0.05):
                try:
                    publisher.probe()
                except Exception:  # the publisher closed: start() fails on its own
                    return

        prober = threading.Thread(target=probe, name="lsl-probe", daemon=True)
        prober.start()
        try:
            ready = child.start()
        except SessionError as e:
            raise LslStartError(f"--lsl: {e}") from e
        finally:
            probing.set()
            prober.join(1.0)
        self.child = child
        self.console.print(f"lsl: {json.dumps(ready)}", markup=False, highlight=False)
        self._watcher = threading.Thread(target=self._watch, name="lsl-watch", daemon=True)
        self._watcher.start()

    def _watch(self) -> None:
        child = self.child
        while child is not None and not self._stop.wait(0.5):
            rc = child.exit_status()
            if rc is not None:
                tail = " | ".join(list(child.lines)[-3:]) or "(no output)"
                line = f"lsl: rig lsl exited mid-session (status {rc}): {tail}"
                self.console.print(
                    f"{line}; the session goes on without LSL (not on the safety path)",
                    markup=False,
                )
                self.failures.append(line)
                return

    def close(self) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(2.0)
        child, self.child = self.child, None
        if child is None:
            return
        died = child.exit_status()
        rc = child.close(5.0)
        self.failures += child.failures
        summary = child.summary
        if summary is not None:
            self.console.print(summary, markup=False, highlight=False)
        elif died is None:
            self.console.print(f"lsl: rig lsl printed no summary (exit status {rc})")
        if died is None and rc not in (0, None):
            self.failures.append(f"lsl: rig lsl exit status {rc} after SIGTERM")


PLAIN_WIDTH = 200  # columns of the summary off a terminal: whole cells, whole lines


def run_session(opts: SessionOptions) -> int:
    """`rig session`: children, bus, display, the Session, the summary; the exit status
    (128 + the signal's number for a session ended by SIGINT, SIGTERM, SIGHUP or SIGQUIT)."""
    # off a terminal (a file, a CI log) rich assumes 80 columns and cuts the summary's cells
    console = Console(stderr=False, highlight=False, soft_wrap=True,
                      width=None if sys.stdout.isatty() else PLAIN_WIDTH)  # fmt: skip
    with SignalStop(say=lambda text: console.print(text, markup=False)) as guard:
        return _run_session(opts, console, guard)


def _run_session(opts: SessionOptions, console: Console, guard: SignalStop) -> int:
    try:
        cfg = load_config(opts)
        plans = make_plans(cfg, opts)
    except (ConfigError, ValueError) as e:
        console.print(f"rig session: refused before any motion: {e}", markup=False)
        return 2
    if opts.demo_stop:
        console.print(
            f"demo stop: the last experiment goes to session.depth_max_mm = "
            f"{plans[-1].depth_mm:g} mm, past the {cfg['safety']['force_limit_n']:g} N force "
            "limit of the mock phantom, to show the threshold stop"
        )
    session_id = opts.session_id or session_id_now()
    out_dir = Path(opts.out) / session_id
    mock: MockChild | None = None
    estimator: EstimatorChild | None = None
    publisher: bus.Publisher | None = None
    display = None
    control = None
    results: list[ExperimentResult] = []
    failures: list[str] = []
    failure: str | None = None
    interrupted = False
    lsl_error: str | None = None
    lsl = _LslBeside(console, opts, session_id, failures) if opts.lsl else None
    try:
        if opts.mock:
            mock = MockChild(opts.config_path, opts.truth, opts.mock_args)
            cfg = _start_mock(mock, opts, cfg, console)
        try:
            publisher = bus.Publisher.from_config(cfg["bus"])
            console.print(f"bus: publishing volume, wrench, pose, event on {publisher.endpoint}")
        except bus.BusError as e:
            if opts.estimate is not None:  # the estimator lives on the volume stream
                raise SessionError(f"bus: cannot publish volumes for the estimator: {e}") from e
            console.print(f"bus: not publishing ({e})", markup=False)
        if opts.estimate is not None:
            estimator = EstimatorChild(
                Path(opts.estimate), publisher.endpoint, cfg["bus"]["estimate_endpoint"],
                opts.config_path, opts.estimate_device,
                core_layout_mode=cfg["serve"]["core_layout"],
            )  # fmt: skip
            console.print(f"estimator: starting rig serve --checkpoint {opts.estimate}")
            ep = estimator.start(cfg["session"]["estimate_wait_s"])
            cfg = cfg.replace(bus={"estimate_endpoint": ep})
            console.print(f"estimator: publishing estimate on {ep}", markup=False)
        control = _start_control(console)
        if control is not None:  # a `rig display` of this config serves its page here
            control.allow_display_port(cfg["display"]["port"])
        if opts.display and publisher is not None:
            display = _start_display(console, cfg, publisher, control)
        decide = _operator(opts, console, control)
        session = Session(
            cfg, plans, out_dir, session_id, console=console, quiet=opts.quiet,
            publisher=publisher, decide=decide, listen_bus=True,
            require_estimates=bool(cfg["safety"]["estimate_stop"] or opts.estimate is not None),
            estimator_info={"checkpoint": str(opts.estimate)} if opts.estimate else None,
            on_connected=None if lsl is None else lambda s: lsl.start(s, publisher),
            calibrate=opts.calibrate,
        )  # fmt: skip
        guard.stop = session.stop_for_signal  # from here on a signal trips the session's latch
        if control is not None:
            control.get_latch = lambda: session.latch  # the display's STOP: the session's latch
        try:
            results = session.run(
                progress_factory(console, opts.quiet, cfg["safety"]["force_limit_n"])
            )
        except LslStartError as e:  # before any motion: refused, not aborted
            results = session.results
            lsl_error = str(e)
        except Exception as e:  # the session already closed its files with the reason
            results = session.results
            failure = session.failure or f"{type(e).__name__}: {e}"
        if lsl_error is None:
            failure = failure or session.failure
        interrupted = session.interrupted
        failures += session.failures
    except KeyboardInterrupt:
        interrupted = True
    except SessionError as e:
        failure = str(e)
    finally:
        with deferred():  # a signal now must not cut the children's and files' closing short
            _close_beside(failures, display, control, lsl, estimator, publisher, mock)
    if lsl_error is not None:
        report_failures(console, failures)
        console.print(f"rig session: refused before any motion: {lsl_error}", markup=False)
        return LslStartError.exit_code
    with deferred():  # a signal during the summary: the exit status says so below
        rc = _report(
            console, opts, cfg, out_dir, results, failures, failure, interrupted, guard.signum
        )
    return guard.exit_status if rc == 0 and guard.signum is not None else rc


def progress_factory(console: Console, quiet: bool, limit: float):
    """Each experiment's progress: a bar at a terminal, whole lines in a log, none when quiet."""

    def progress(plan: ExperimentPlan) -> Progress | PlainProgress | None:
        if quiet:
            return None
        kind = Progress if console.is_terminal else PlainProgress
        return kind(console, plan, limit)

    return progress


def _start_mock(mock: MockChild, opts: SessionOptions, cfg, console: Console):
    """`rig mock` in its child process; the config pointed at its endpoints."""
    if opts.truth is not None:
        Path(opts.truth).parent.mkdir(parents=True, exist_ok=True)
    ready = mock.start()
    from mocks.rig import config_overrides  # the mock's endpoints: only with --mock

    console.print(f"mock rig: {json.dumps(ready)}", markup=False, highlight=False)
    return cfg.replace(**config_overrides(ready))


def _operator(opts: SessionOptions, console: Console, control):
    """Who answers a stop: the named operator, a simulated one on the mock rig without a
    terminal, or the person at the terminal (or the display's page)."""
    if opts.clear_stops_as is not None:
        return named_operator(opts.clear_stops_as)
    if opts.mock and not sys.stdin.isatty():
        console.print(
            "mock rig: a simulated operator clears each stop, so every experiment runs "
            "(on a real rig the latch waits for you)"
        )
        return named_operator("mock operator")
    return terminal_operator(opts.quiet, page=control)


def _close_beside(failures: list[str], display, control, lsl, estimator, publisher, mock) -> None:
    """Close what ran beside the session, last started first; what failed is counted."""
    if display is not None:
        try:
            display.close()
        except Exception as e:  # counted and reported in the summary
            failures.append(f"display close: {type(e).__name__}: {e}")
    if control is not None:
        control.close()
        refused = {k: v for k, v in control.refused.items() if v}
        if refused:
            failures.append(f"control: requests refused {refused} (last: {control.last_refusal})")
    if lsl is not None:
        lsl.close()
    if estimator is not None:
        estimator.close()
        failures += estimator.failures
    if publisher is not None:
        publisher.close()
    if mock is not None:
        mock.close()
        failures += mock.failures


def _report(console: Console, opts: SessionOptions, cfg, out_dir: Path,
            results: list[ExperimentResult], failures: list[str], failure: str | None,
            interrupted: bool, signum: int | None = None) -> int:  # fmt: skip
    if results:
        console.print(summary_table(results, cfg["safety"]["force_limit_n"]))
    report_limit(console, results, cfg["safety"]["force_limit_n"], cfg["session"]["force_sensor"])
    report_sensor_link(console, results)
    report_failures(console, failures)
    files = [r.path for r in results if r.path is not None]
    if files:
        console.print(f"experiment files: {out_dir}/ ({', '.join(p.name for p in files)})")
    if opts.truth is not None and opts.mock:
        console.print(f"truth file: {opts.truth}")
    if opts.plot and files:
        from rig.commands.plot import plot_experiment  # matplotlib: only with --plot

        png = files[0].with_suffix(".png")
        plot_experiment(files[0], png)
        console.print(f"plot: {png}")
    if failure:
        console.print(f"[bold red]session aborted[/]: {failure}")
        return 1
    if signum not in (None, signal.SIGINT):
        console.print(
            f"[bold red]session ended by {signal.Signals(signum).name}[/]: hexapod stopped"
        )
        return 128 + signum
    if interrupted or signum is not None:
        console.print("[bold red]session interrupted by the operator[/]: hexapod stopped")
        return 130
    return 0

"""Fixtures shared across test modules: one recorded mock session, and a model trained on it.

`recorded_session` records a short session once per test run, through the real `rig session
--mock` code path (`rig.commands.session.run_session`: the mock rig in a child process, the bus,
the recorder), so the training and live-estimation tests learn from the same kind of files the rig
writes. `trained_checkpoint` trains the cheapest model of the zoo (resnet2d-s, single depth maps)
on it once; the learning test checks what it learned, the estimate-session tests run it live.

The tiers (docs/testing.md): `pytest_collection_modifyitems` below marks every test
`integration`, `browser` or `training` from the fixtures it uses and from what its own code, and
the tests/ helpers it calls, start (a process, a mock rig, a session, Chromium, a training run, an
export); `timing` is the explicit list TIMING. `make check` runs what is left unmarked.
"""

from __future__ import annotations

import inspect
import re
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

# A shell starts a background job with SIGINT ignored, and every process it starts inherits
# that: a `rig` child would then ignore the Ctrl-C the interrupt tests send it. The suite
# handles SIGINT itself, so its children start with the default disposition however it runs.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def child_rig(request: pytest.FixtureRequest, tmp_path: Path):
    """The mock rig in its own process, driven over `rig mock --control-stdin`
    (tests._session_helpers.ControlledMockRig); the `mock_rig` marker's overrides apply."""
    from tests._session_helpers import ControlledMockRig

    marker = request.node.get_closest_marker("mock_rig")
    overrides = dict(marker.kwargs.get("overrides") or {}) if marker else {}
    rig = ControlledMockRig(tmp_path, overrides)
    try:
        yield rig
    finally:
        rig.close()


@pytest.fixture
def no_threads_left():
    """Fails a test whose grabber or mock threads outlive its fixtures (use with usefixtures)."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 3
    while True:
        left = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
        if not left:
            return
        if time.monotonic() > deadline:
            pytest.fail(f"threads left running: {left}")
        time.sleep(0.05)


# fast approach, no measured-force stop, every depth drawn in the paper's 1-3 mm (no --demo-stop:
# its last-to-max-depth push has rate-dependent ~2-3 N peaks a single-frame model cannot fit), and
# ephemeral bus ports so parallel test runs never collide
RECORD_OVERRIDES = {
    "session": {"approach_height_mm": 0.3, "approach_speed": 1.0},
    "safety": {"force_limit_n": 8.0},
    "bus": {"endpoint": "tcp://127.0.0.1:0", "estimate_endpoint": "tcp://127.0.0.1:0"},
}
EXPERIMENTS = 3
DURATION_S = 6.0
HELD_OUT = "exp-001"  # the middle experiment: its forces lie inside the training range
MODEL = "resnet2d-s"
STEPS = 600


@pytest.fixture(scope="session")
def recorded_session(tmp_path_factory) -> dict:
    """3 sine experiments x 6 s on the default mock rig (clock offsets, drift, jitter)."""
    from rig.commands.session import run_session
    from rig.session import SessionOptions

    out = tmp_path_factory.mktemp("recorded")
    opts = SessionOptions(
        mock=True, experiments=EXPERIMENTS, trajectory="sine", duration_s=DURATION_S,
        out=out, seed=11, session_id="rec", quiet=True, overrides=RECORD_OVERRIDES,
        clear_stops_as="test operator",
    )  # fmt: skip
    rc = run_session(opts)
    folder = out / "rec"
    files = sorted(folder.glob("exp-*.h5"))
    assert rc == 0 and len(files) == EXPERIMENTS, (rc, files)
    return {"dir": folder, "files": files, "held_out": HELD_OUT}


@pytest.fixture(scope="session")
def trained_checkpoint(recorded_session, tmp_path_factory) -> dict:
    """resnet2d-s trained for 600 steps (a few seconds) on the recorded session, exp-001 held
    out."""
    from inference.train import TrainConfig, train

    out = tmp_path_factory.mktemp("trained") / f"{MODEL}.pt"
    cfg = TrainConfig(
        data=[str(recorded_session["dir"])], model=MODEL, out=str(out), p=1, epochs=1000,
        max_steps=STEPS, batch=8, lr=1e-3, seed=3, val=[HELD_OUT], val_every=5, progress=False,
    )  # fmt: skip
    result = train(cfg, log=lambda line: None)
    return {"path": Path(out), "result": result, "steps": STEPS, **recorded_session}


# --- the tiers (docs/testing.md) -----------------------------------------------------------------

TIERS = ("integration", "browser", "training")  # `make check` runs what carries none of them
TESTS_DIR = Path(__file__).resolve().parent

# Fixtures whose cost is known: their marks are applied and their code is not scanned.
FIXTURE_MARKS: dict[str, tuple[str, ...]] = {
    "mock_rig": ("integration",),  # rig.testing: the whole mock rig (its OCT renders in a child)
    "child_rig": ("integration",),  # `rig mock --control-stdin` in its own process
    "recorded_session": ("integration",),  # a whole `rig session --mock`
    "trained_checkpoint": ("integration", "training"),  # trains on the recorded session
    "browser": ("browser",),  # test_display.py: headless Chromium over DevTools
    "short_run": ("integration",),  # test_bench_session.py: rig.bench.session runs sessions
}

# What a test's code (its body, its fixtures' and the tests/ helpers they call) starts.
PATTERNS: dict[str, re.Pattern] = {
    "integration": re.compile(
        r"\bsubprocess\.(?:run|Popen|call|check_call|check_output)\("
        r"|\b(?:ChildMockRig|ControlledMockRig|MockChild|MockRig|RenderProcess|start_mock_rig"
        r"|run_session|run_session_cli|Session)\("
        r"|\brender_process\s*=\s*True|\btorchrun\b|\bsys\.executable\b"
        # the CLI in-process with --mock starts `rig mock` as its child
        r"|\bmain\(\s*\[[^\]]*[\"']--mock[\"']"
    ),
    "browser": re.compile(r"chromium", re.IGNORECASE),
    "training": re.compile(
        r"\b(?:train|run_all|export_checkpoint|export_module)\("
        r"|[\[(,]\s*[\"'](?:train|export|study)[\"']\s*,"
    ),
}
_CALLED = re.compile(r"\b([A-Za-z_]\w*)\s*\(")

# Tests that assert a timing quality of live streams or stops (sync RMS against the truth,
# latency, de-jitter, rates over wall-clock time, stop latency): the ones a slow spell of a
# shared host fails first. Explicit, because no fixture says it; a name that no longer exists in
# its collected module is a usage error, so a rename cannot drop the mark silently.
TIMING: dict[str, str] = {
    "test_session.py::test_ten_second_session_has_600_volumes_and_5000_wrench_samples_without_drops": "rates over the recorded span",
    "test_session.py::test_volume_times_match_the_true_mid_acquisition_times_up_to_a_constant_latency": "volume time RMS against the truth",
    "test_session.py::test_commanded_and_measured_motion_agree_along_the_needle": "motion lag bound",
    "test_calibrate_latency.py::test_on_the_mock_the_command_recovers_the_hidden_latency": "recovered OCT latency within 1 ms",
    "test_bluesky.py::test_the_volume_reading_is_the_next_volume_with_its_depth_map": "reading time within half a period",
    "test_ftsensor_udp.py::test_two_seconds_at_500hz_give_1000_records_and_none_lost": "500 Hz over 2 s",
    "test_ftsensor_udp.py::test_dejittered_times_track_the_send_times_under_1ms_jitter_and_1000ppm_drift": "de-jitter RMS",
    "test_ftsensor_udp.py::test_dejittered_times_stay_on_the_send_times_through_400ms_receive_stalls": "de-jitter through stalls",
    "test_oct_stream.py::test_two_seconds_at_60_hz_give_120_contiguous_volumes": "60 Hz over 2 s",
    "test_oct_stream.py::test_mid_acquisition_times_match_the_mocks_truth_with_jitter_and_drift": "volume time error against the truth",
    "test_oct_stream.py::test_a_stalls_late_burst_does_not_bend_the_clock_fit": "clock fit through a late burst",
    "test_oct_mock.py::test_a_starved_sender_loses_old_frames_and_never_falls_seconds_behind": "send lag bound",
    "test_serve.py::test_service_keeps_up_with_60_hz_volumes_and_estimates_each_one": "keeps up with 60 Hz",
    "test_serve.py::test_a_service_slower_than_its_volumes_drains_the_backlog_in_flight_and_lags_one_estimate": "estimate age < 3 estimator delays",
    "test_trajectory.py::test_executor_keeps_its_rate_without_drift_over_10_s": "command rate and lateness over 10 s",
    "test_hexapod_driver.py::test_stop_now_from_another_thread_stops_while_a_query_waits": "stop latency < 0.5 s",
    "test_hostile_gcs.py::test_stop_now_is_bounded_while_a_write_is_blocked_on_a_controller_that_never_reads": "stop latency bound",
    "test_hostile_gcs.py::test_serial_stop_now_is_bounded_while_a_write_is_blocked": "stop latency bound",
    "test_hostile_gcs.py::test_stop_now_on_an_idle_link_never_waits_for_an_answer_from_a_controller_gone_silent": "stop latency bound",
    "test_hostile_bus.py::test_a_flood_of_rejected_messages_cannot_hold_recv_past_its_deadline": "recv deadline bound",
    "test_hostile_bus.py::test_a_message_of_a_million_parts_costs_no_memory_and_no_time": "recv of a million parts within 15 s",
    "test_recorder.py::test_sigkill_leaves_a_readable_file_with_everything_up_to_one_second_before": "data up to 1 s before a kill",
    "test_session_faults.py::test_kill_9_mid_experiment_leaves_a_readable_file_up_to_1_s_before": "data up to 1 s before a kill",
    "test_session_faults.py::test_a_disk_filling_up_mid_experiment_stops_motion_and_closes_the_file_saying_so": "stop after the write error, in time order",
    "test_estimate_session.py::test_a_session_without_force_sensor_is_protected_by_estimates_alone": "estimate backlog bound in time",
}


def _source(obj) -> str:
    """The code of a function or class from its `def`/`class` line (decorators left out: a
    parametrize list naming "train" is not a training run)."""
    try:
        lines, _ = inspect.getsourcelines(obj)
    except (OSError, TypeError):
        return ""
    for i, line in enumerate(lines):
        if line.lstrip().startswith(("def ", "async def ", "class ")):
            return "".join(lines[i:])
    return "".join(lines)


def _in_tests(obj) -> bool:
    try:
        return Path(inspect.getsourcefile(obj)).resolve().is_relative_to(TESTS_DIR)
    except (OSError, TypeError):
        return False


_scanned: dict[object, frozenset[str]] = {}


def _scan(obj, depth: int = 0) -> frozenset[str]:
    """The tiers that obj's code, and the tests/ functions and classes it calls, start."""
    obj = inspect.unwrap(getattr(obj, "__func__", obj))
    try:
        if obj in _scanned:
            return _scanned[obj]
    except TypeError:
        return frozenset()
    _scanned[obj] = frozenset()  # a cycle adds nothing
    text = _source(obj)
    found = {tier for tier, pattern in PATTERNS.items() if pattern.search(text)}
    if depth < 4:
        module = sys.modules.get(getattr(obj, "__module__", ""), None)
        names = getattr(obj, "__globals__", None) or (vars(module) if module else {})
        for name in set(_CALLED.findall(text)):
            callee = names.get(name)
            if (inspect.isfunction(callee) or inspect.isclass(callee)) and _in_tests(callee):
                found |= _scan(callee, depth + 1)
    _scanned[obj] = frozenset(found)
    return _scanned[obj]


def tiers_of(item: pytest.Item) -> set[str]:
    """The tier marks a test earns from its fixtures and its code."""
    found: set[str] = set()
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    for name in item.fixturenames:
        if name in FIXTURE_MARKS:
            found.update(FIXTURE_MARKS[name])
        elif defs.get(name) and _in_tests(defs[name][-1].func):
            found |= _scan(defs[name][-1].func)
    if isinstance(item, pytest.Function):
        found |= _scan(item.obj)
    return found


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    modules = {}
    for item in items:
        have = {m.name for m in item.iter_markers()}
        for tier in sorted(tiers_of(item) - have):
            item.add_marker(getattr(pytest.mark, tier))
        key = f"{item.path.name}::{item.nodeid.split('::', 1)[1].split('[')[0]}"
        if key in TIMING and "timing" not in have:
            item.add_marker(pytest.mark.timing)
        modules.setdefault(item.path.name, item.module if hasattr(item, "module") else None)
    stale = [
        key
        for key in TIMING
        if key.split("::")[0] in modules
        and modules[key.split("::")[0]] is not None
        and not hasattr(modules[key.split("::")[0]], key.split("::")[1])
    ]
    if stale:
        raise pytest.UsageError(f"tests/conftest.py TIMING names tests that do not exist: {stale}")


# A test that starts a process belongs to a slow tier. When the run excludes the integration
# tier (`make check`), a Python child, torchrun or a browser started by an unmarked test fails it
# at teardown, naming the command, so a test the patterns above miss is found the first time it
# runs in the fast tier.
_spawned: list[str] | None = None


# what counts as a process here: a Python child (a mock rig, a session, a service, the rig CLI),
# torchrun or a browser; a library's own short call of a system tool (PIPython runs `file -b` on
# the interpreter through the platform module) is none of the tiers' business
_COUNTED = ("python", "rig", "torchrun", "chromium")


def _audit(event: str, args) -> None:
    if _spawned is None or event != "subprocess.Popen":
        return
    argv = args[1] if isinstance(args[1], list | tuple) else [args[1]]
    program = str(args[0] if args[0] is not None else (argv[0] if argv else ""))
    if Path(program).name.startswith(_COUNTED) or program == sys.executable:
        _spawned.append(" ".join(map(str, argv))[:160])


def _excludes_integration(expr: str) -> bool:
    """Whether a `-m` expression selects fast-tier tests (timing or not) but no integration test."""
    if not expr:
        return False
    try:
        from _pytest.mark.expression import Expression

        compiled = Expression.compile(expr)

        def selects(marks: set[str]) -> bool:
            return compiled.evaluate(lambda name, **kw: name in marks)

        fast = selects(set()) or selects({"timing"})
        return fast and not (selects({"integration"}) or selects({"integration", "timing"}))
    except Exception:  # a private API: read the text if it moves
        return "not integration" in expr and "not (" not in expr


def pytest_configure(config: pytest.Config) -> None:
    config._fast_tier_guard = _excludes_integration(config.getoption("markexpr", "") or "")  # type: ignore[attr-defined]
    if config._fast_tier_guard:  # type: ignore[attr-defined]
        sys.addaudithook(_audit)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item: pytest.Item):
    global _spawned
    if getattr(item.config, "_fast_tier_guard", False) and not any(
        item.get_closest_marker(tier) for tier in TIERS
    ):
        _spawned = []
    return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem):
    global _spawned
    try:
        return (yield)
    finally:
        spawned, _spawned = _spawned, None
        if spawned:
            pytest.fail(
                f"{item.nodeid} is in the fast tier but started a process ({spawned[0]!r}): "
                "mark its module `pytestmark = pytest.mark.integration`, or teach "
                "tests/conftest.py (FIXTURE_MARKS, PATTERNS) what it uses; see docs/testing.md",
                pytrace=False,
            )

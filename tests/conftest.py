"""Fixtures shared across test modules: one recorded mock session, and a model trained on it.

`recorded_session` records a short session once per test run, through the real `rig session
--mock` code path (`rig.commands.session.run_session`: the mock rig in a child process, the bus,
the recorder), so the training and live-estimation tests learn from the same kind of files the rig
writes. `trained_checkpoint` trains the cheapest model of the zoo (resnet2d-s, single depth maps)
on it once; the learning test checks what it learned, the estimate-session tests run it live.
"""

from __future__ import annotations

import signal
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

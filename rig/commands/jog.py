"""`rig jog`: move the hexapod by hand in small steps, through the armed safety path (rig/jog.py).

The screen shows the pose, the needle tip's height above the expected surface, the live tip
force against its limit, the step and the latch; the keys are listed on it. It needs a terminal
(it reads single keys); off one it refuses (exit 2). Exit 0 on `q`, 128 + n on a signal (the
latch trips first, `#24` as in a session).
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import termios
import tty
from pathlib import Path

FORCE_LIMIT_MAX_N = 36.0  # the Nano43's force range
KEYS = ("x/X y/Y z/Z: -/+ along the axis   i/o: in/out along the needle   a: to the approach "
        "height   [ ]: step   t: tare   s: save position   c: clear a stop   SPACE: STOP   q: quit")  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    add_config_option(parser)
    parser.add_argument("--mock", action="store_true", help="jog the mock rig (started here)")
    parser.add_argument("--truth", type=Path,
                        help="with --mock: the mock's truth file (what the controller received)")  # fmt: skip
    parser.add_argument("--positions", type=Path, default=Path("positions.toml"),
                        help="the TOML file `s` saves named positions to (default positions.toml)")  # fmt: skip
    parser.add_argument("--force-limit", type=float, metavar="N",
                        help="the measured-force stop for this jog [N] (default: safety.force_limit_n)")  # fmt: skip


def _screen(snap: dict, prompt: str | None):
    from rich.panel import Panel
    from rich.table import Table

    from rig.jog import describe_trip, force_text

    t = Table.grid(padding=(0, 2))
    t.add_column(justify="right", style="bold")
    t.add_column()
    p = snap["pose"]
    t.add_row(
        "pose",
        "X {:+.3f}  Y {:+.3f}  Z {:+.3f} mm   U {:+.3f}  V {:+.3f}  W {:+.3f} deg".format(*p),
    )
    t.add_row("tip", f"{snap['above_surface_mm']:+.3f} mm above the expected surface")
    t.add_row("force", force_text(snap["force_n"], snap["limit_n"]))
    t.add_row("step", f"{snap['step_mm']:g} mm" + ("   (moving)" if snap["busy"] else ""))
    t.add_row("latch", describe_trip(snap["trip"]), style="bold red" if snap["trip"] else None)
    t.add_row("last", f"[{snap['finished']}] {snap['message']}")
    if prompt is not None:
        t.add_row("save as", prompt + "_  (Enter saves, Esc cancels)")
    t.add_row("keys", KEYS)
    return Panel(t, title="rig jog", border_style="red" if snap["trip"] else "green")


def _read_keys(fd: int, timeout_s: float) -> str:
    ready, _, _ = select.select([fd], [], [], timeout_s)
    return os.read(fd, 64).decode("utf-8", errors="ignore") if ready else ""


def _loop(jog, console) -> None:
    from rich.live import Live

    fd = sys.stdin.fileno()
    prompt: str | None = None
    with Live(_screen(jog.snapshot(), prompt), console=console, screen=True,
              auto_refresh=False) as live:  # fmt: skip
        while True:
            for k in _read_keys(fd, 0.1):
                if prompt is not None:  # typing a position's name
                    if k in "\r\n":
                        jog.save(prompt)
                        prompt = None
                    elif k == "\x1b":
                        prompt, jog.message = None, "not saved"
                    elif k in ("\x7f", "\b"):
                        prompt = prompt[:-1]
                    elif k.isprintable():
                        prompt += k
                elif k == "q":
                    return
                elif k == "s":
                    prompt = ""
                else:
                    jog.key(k)
            live.update(_screen(jog.snapshot(), prompt), refresh=True)


def run(args: argparse.Namespace) -> int:
    import tempfile

    from rich.console import Console

    from rig import safety
    from rig.cli import UsageError
    from rig.config import load
    from rig.interactive import RigRuntime
    from rig.jog import Jog
    from rig.signal_stop import SessionSignal, SignalStop

    if not sys.stdin.isatty():
        raise UsageError("rig jog reads single keys: run it in a terminal")
    cfg = load(args.config)
    if args.truth is not None and not args.mock:
        raise UsageError("--truth is the mock's: it goes with --mock")
    if args.force_limit is not None:
        if not 0 < args.force_limit <= FORCE_LIMIT_MAX_N:
            raise UsageError(f"--force-limit {args.force_limit:g}: must be > 0 and <= "
                             f"{FORCE_LIMIT_MAX_N:g} N (the sensor's range)")  # fmt: skip
        cfg = cfg.replace(safety={"force_limit_n": float(args.force_limit)})
    console = Console()
    old = termios.tcgetattr(sys.stdin.fileno())
    with (
        tempfile.TemporaryDirectory(prefix="rig-jog-") as tmp,
        SignalStop(say=console.print) as guard,
    ):
        mock = None
        rt = None
        jog = None
        try:
            if args.mock:
                from mocks.rig import config_overrides
                from rig.children import MockChild

                mock = MockChild(args.config, args.truth or Path(tmp) / "truth.h5")
                cfg = cfg.replace(**config_overrides(mock.start()))
            console.print("rig jog: connecting, referencing if needed, taring out of contact",
                          markup=False)  # fmt: skip
            rt = RigRuntime(cfg, out_dir=tmp, session_id="jog", log=lambda text: None)
            rt.open()
            guard.stop = lambda name: rt.latch.trip(*safety.signal_trip(name))
            jog = Jog(rt, args.positions)
            tty.setcbreak(sys.stdin.fileno())
            _loop(jog, console)
        except SessionSignal as e:
            return e.exit_status
        finally:
            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, old)
            if jog is not None:
                jog.close()
            if rt is not None:
                rt.close()
            if mock is not None:
                mock.close()
    console.print("rig jog: done", markup=False)
    return 0

"""`rig calibrate tool|surface|latency`: measure what the README used to ask for by hand.

Each action opens the rig as a session does (devices, the same safety path: workspace checks,
force limit, watchdogs, the latch), prints what it will move, moves, fits, refuses what it cannot
trust (exit 1, saying why), prints a table, draws a PNG, and writes a TOML fragment (`--out`) to
merge into rig.toml: `[tool]` (mass, centre of mass, mounting rotation), `[session]`
(surface_z_mm, surface_tilt_deg) or `[oct]` (latency_offset_ns). With `--mock` it runs against
the mock rig in a child process, whose hidden truth (`[mock]`, the truth file's attributes) the
fit never reads. See docs/calibration.md.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import tomli_w
from rich.console import Console

ACTIONS = ("tool", "surface", "latency")
SECTION = {"tool": "tool", "surface": "session", "latency": "oct"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    parser.add_argument("action", choices=ACTIONS, help="what to calibrate")
    add_config_option(parser)
    parser.add_argument("--mock", action="store_true", help="against the mock rig (a child)")
    parser.add_argument("--truth", type=Path, help="with --mock: the mock rig's truth file")
    parser.add_argument("--seed", type=int, help="with --mock: the world's seed ([mock] seed)")
    parser.add_argument(
        "--out", type=Path, help="the TOML fragment (default: calibrate-ACTION.toml); the "
        "report's PNG goes beside it",
    )  # fmt: skip


def _mock_config(paths: list[Path] | None, seed: int | None, tmp: Path) -> list[Path] | None:
    """The config the mock child reads: the user's files, with [mock] seed replaced when given."""
    from rig.config import merge_files

    if seed is None:
        return paths
    data = merge_files(paths)[0]
    data.setdefault("mock", {})["seed"] = int(seed)
    out = tmp / "mock.toml"
    out.write_text(tomli_w.dumps(data), encoding="utf-8")
    return [out]


def plan_text(action: str, cfg) -> str:
    c, s = cfg["calibrate"], cfg["session"]
    if action == "tool":
        return (
            f"will move: {c['tool_poses']} orientations within U V W +-{list(c['tool_range_deg'])} "
            f"deg (back to 0 0 0 every {c['tool_reference_every']}), the tip "
            f"{c['tool_height_mm']:g} mm above the expected surface (session.surface_z_mm = "
            f"{s['surface_z_mm']:g}); {c['settle_s']:g} s settle + {c['average_s']:g} s average "
            "each; the needle must be in air"
        )
    if action == "surface":
        return (
            f"will move: {c['surface_points']} contact searches (centre + circle of "
            f"{c['surface_radius_mm']:g} mm) from {s['approach_height_mm']:g} mm above the expected "
            f"surface at {s['approach_speed']:g} mm/s, each retracted"
        )
    return (
        f"will move: a contact search, then a sine of {c['latency_amplitude_mm']:g} mm at "
        f"{c['latency_freq_hz']:g} Hz around {c['latency_depth_mm']:g} mm past contact for "
        f"{c['latency_duration_s']:g} s, then retract"
    )


def run(args: argparse.Namespace) -> int:
    from rig.cli import UsageError
    from rig.commands.checks import writable_file
    from rig.config import load

    if args.truth is not None and not args.mock:
        raise UsageError("--truth needs --mock (a real rig has no truth file)")
    if args.seed is not None and not args.mock:
        raise UsageError("--seed needs --mock (it seeds the mock world)")
    out = Path(args.out) if args.out is not None else Path(f"calibrate-{args.action}.toml")
    writable_file(out, "--out")
    if args.truth is not None:
        writable_file(args.truth, "--truth")
    cfg = load(args.config)  # refused here (exit 2) before anything connects
    console = Console(highlight=False, soft_wrap=True)
    with tempfile.TemporaryDirectory(prefix="rig-calibrate-") as tmp:
        mock = None
        if args.mock:
            from mocks.rig import config_overrides
            from rig.children import MockChild

            mock = MockChild(_mock_config(args.config, args.seed, Path(tmp)), args.truth)
            cfg = cfg.replace(**config_overrides(mock.start()))
        try:
            console.print(plan_text(args.action, cfg), markup=False)
            return _calibrate(args.action, cfg, out, console)
        finally:
            if mock is not None:
                mock.close()


def _calibrate(action: str, cfg, out: Path, console: Console) -> int:
    from rig import safety
    from rig.calibrate import report
    from rig.calibrate.motion import CalibrationRig
    from rig.calibrate.steps import run_on
    from rig.signal_stop import SignalStop

    before = cfg
    say = lambda t: console.print(t, markup=False)  # noqa: E731
    # a signal stops the hexapod first, as in a session; SessionSignal unwinds (exit 128 + n)
    with SignalStop(say=say) as guard, CalibrationRig.open(cfg, log=say) as rig:
        guard.stop = lambda name: rig.safety.latch.trip(*safety.signal_trip(name))
        try:
            _, results = run_on(rig, [action])
        finally:
            rig.close()
    png = out.with_suffix(".png")
    if action == "tool":
        fit, sw = results["tool"]
        console.print(report.tool_summary(fit, before["tool"]))
        console.print(report.tool_table(fit, sw))
        b, a = fit.extra["before_n"], fit.extra["after_n"]
        console.print(
            f"out-of-contact |tip force| over the sweep: max {1e3 * b.max():.2f} mN before, "
            f"{1e3 * a.max():.2f} mN after (per-sample noise {1e3 * sw.sample_std[0]:.2f} mN)"
        )
        report.plot_tool(fit, sw, png)
        values = fit.tool_section(before["tool"])
    elif action == "surface":
        fit = results["surface"]
        console.print(report.surface_table(fit, before["session"]))
        report.plot_surface(fit, png)
        values = fit.session_section()
    else:
        res = results["latency"]
        console.print(report.latency_table(res))
        report.plot_latency(res, png)
        values = res.oct_section()
    date = results["attrs"][action]["date_utc"]
    report.write_fragment(
        out, SECTION[action], values, f"rig calibrate {action}, {date}: merge into rig.toml"
    )
    console.print(f"wrote {out} ([{SECTION[action]}]) and {png}", markup=False)
    return 0

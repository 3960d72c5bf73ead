"""`rig doctor`: check each configured device without moving anything (rig/doctor.py).

One table: device, check, measured, expected, verdict, and what to do for each that is not ok.
Exit 0 when nothing failed (warnings allowed), 4 when a device is missing or not what the
configuration says, 2 for a configuration that does not load.
"""

from __future__ import annotations

import argparse
import errno
import json
import sys
import tempfile
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

    add_config_option(parser)
    parser.add_argument("--mock", action="store_true", help="check the mock rig (started here)")
    parser.add_argument("--seconds", type=float, default=3.0,
                        help="how long each stream's rate is measured (default 3 s)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("runs"),
                        help="where sessions will write (its free space is checked)")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="the checks as JSON")
    parser.add_argument("--estimate", type=Path, metavar="CKPT",
                        help="also check that this estimator checkpoint loads and makes an "
                             "estimate from volumes of the configured [oct] shape")  # fmt: skip
    parser.add_argument("--fragments", type=Path, default=Path("."), metavar="DIR",
                        help="where rig calibrate wrote its calibrate-*.toml fragments (their age, "
                             "and whether the config holds them; default: here)")  # fmt: skip
    from rig.doctor.probes import PROBES

    parser.add_argument("--confirm", metavar="FACT", choices=sorted(PROBES),
                        help="instead of the checks, the safe probe that settles one fact "
                             "docs/protocols.md marks unconfirmed: " + ", ".join(sorted(PROBES)))  # fmt: skip
    parser.add_argument("--dry-run", action="store_true",
                        help="with --confirm: print what the probe would send, send nothing")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from rig.cli import DEVICE, UsageError
    from rig.config import load
    from rig.doctor import OK, failed, run_checks

    if not 0.5 <= args.seconds <= 60:
        raise UsageError(f"--seconds {args.seconds:g}: must be between 0.5 and 60")
    cfg = load(args.config)  # refused here (exit 2)
    if args.dry_run and not args.confirm:
        raise UsageError("--dry-run goes with --confirm FACT (the checks only ever query)")
    if args.estimate is not None and not args.estimate.is_file():
        raise FileNotFoundError(
            errno.ENOENT, "no such checkpoint file (--estimate)", str(args.estimate)
        )
    if args.confirm and args.json:
        raise UsageError("--json is for the checks; --confirm prints what the device answered")
    console = Console(highlight=False, soft_wrap=True, width=None if sys.stdout.isatty() else 200)
    say = (lambda text: None) if args.json else (lambda text: console.print(text, markup=False))
    with tempfile.TemporaryDirectory(prefix="rig-doctor-") as tmp:
        mock = None
        if args.mock:
            from mocks.rig import config_overrides
            from rig.children import MockChild

            mock = MockChild(args.config, Path(tmp) / "truth.h5")
            cfg = cfg.replace(**config_overrides(mock.start()))
        try:
            if args.confirm:
                from rig.doctor.probes import run_probe

                return run_probe(cfg, args.confirm, say, dry_run=args.dry_run)
            checks = run_checks(cfg, args.seconds, args.out, log=say, estimate=args.estimate,
                                fragments=args.fragments)  # fmt: skip
        finally:
            if mock is not None:
                mock.close()
    bad = failed(checks)
    if args.json:
        print(json.dumps([c.as_dict() for c in checks], indent=2))
    else:
        t = Table(title="rig doctor (nothing was moved)")
        for col in ("device", "check", "measured", "expected", "verdict", "what to do"):
            t.add_column(col, overflow="fold")
        for c in checks:
            style = None if c.verdict == OK else ("red" if c.verdict == "FAIL" else "yellow")
            cells = (c.device, c.check, c.measured, c.expected, c.verdict, c.fix)
            t.add_row(*(escape(x) for x in cells), style=style)  # "[tool]" is text, not markup
        console.print(t)
        console.print(f"{len(checks)} checks: {len(bad)} failed, "
                      f"{sum(c.verdict == 'warn' for c in checks)} warnings", markup=False)  # fmt: skip
    return DEVICE if bad else 0

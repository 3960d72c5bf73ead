"""`rig config`: the configuration as the declarations (rig/settings.py) state it.

    rig config --schema                 the JSON Schema of rig.toml (types, ranges, choices,
                                        units, defaults; no unknown keys), for editors
    rig config --show [--config F]      the merged, validated configuration as TOML
    rig config --write-default [PATH]   regenerate rig/default.toml from the declarations

A refused --config prints every error and exits 2, as every other command does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--schema", action="store_true", help="print the JSON Schema of rig.toml")
    what.add_argument(
        "--show", action="store_true", help="print the merged, validated configuration (TOML)"
    )
    what.add_argument(
        "--write-default",
        nargs="?",
        const="",
        metavar="PATH",
        help="write the documented default file (default: the package's rig/default.toml)",
    )
    parser.add_argument("--config", type=Path, help="a user rig.toml (with --show)")


def run(args: argparse.Namespace) -> int:
    from rig import settings_export
    from rig.cli import UsageError

    if args.config is not None and not args.show:
        raise UsageError("--config goes with --show")
    if args.schema:
        sys.stdout.write(settings_export.json_schema_text())
        return 0
    if args.show:
        from rig.config import load

        sys.stdout.write(load(args.config).text)
        return 0
    path = Path(args.write_default) if args.write_default else default_path()
    path.write_text(settings_export.default_toml(), encoding="utf-8")
    print(f"rig config: wrote {path}", file=sys.stderr)
    return 0


def default_path() -> Path:
    return Path(__file__).resolve().parent.parent / "default.toml"

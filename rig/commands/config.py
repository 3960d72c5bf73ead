"""`rig config`: the configuration as the declarations (rig/settings.py) state it.

    rig config --schema                 the JSON Schema of rig.toml (types, ranges, choices,
                                        units, defaults; no unknown keys), for editors
    rig config --show [--config F]      the merged, validated configuration as TOML
    rig config --write-default [PATH]   regenerate rig/default.toml from the declarations
                                        (an existing PATH only with --force)

A refused --config prints every error and exits 2, as every other command does. An existing
PATH is someone's file (most likely their edited rig.toml): it is replaced only with --force.
The package's own rig/default.toml (no PATH) is the generated file itself, so regenerating it
needs no --force.
"""

from __future__ import annotations

import argparse
import errno
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rig.config import add_config_option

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
    add_config_option(parser, "a user rig.toml (with --show: each value's file is named)")
    parser.add_argument(
        "--force", action="store_true", help="with --write-default PATH: replace an existing file"
    )


def provenance(paths, cfg) -> str:
    """TOML comments naming the file each user-set value came from (several --config files
    merge key by key, a later file winning): which file set a safety limit is never a guess."""
    import json

    from rig.config import merge_files

    origin = merge_files(paths)[1]
    if not origin:
        return ""
    lines = ["# set by the --config files (merged in order, a later file's key wins); every other "
             "value is the default"]  # fmt: skip
    for key, src in origin.items():
        section, _, name = key.partition(".")
        value = cfg[section][name] if name else "(section)"
        lines.append(f"#   {key} = {json.dumps(value, default=str)}  <- {src}")
    return "\n".join(lines) + "\n\n"


def run(args: argparse.Namespace) -> int:
    from rig import settings_export
    from rig.cli import UsageError

    if args.config is not None and not args.show:
        raise UsageError("--config goes with --show")
    if args.force and not args.write_default:
        raise UsageError("--force goes with --write-default PATH")
    if args.schema:
        sys.stdout.write(settings_export.json_schema_text())
        return 0
    if args.show:
        from rig.config import load

        cfg = load(args.config)
        sys.stdout.write(provenance(args.config, cfg) + cfg.text)
        return 0
    if not args.write_default:
        path = default_path()
        path.write_text(settings_export.default_toml(), encoding="utf-8")
    else:
        path = Path(args.write_default)
        if path.is_dir():  # exit 3 (rig.cli), as for any output path that cannot be written
            raise IsADirectoryError(errno.EISDIR, "is a directory, not a file to write", str(path))
        # "x": the existence check and the creation are one step, so no file appears between them
        try:
            with open(path, "w" if args.force else "x", encoding="utf-8") as f:
                f.write(settings_export.default_toml())
        except FileExistsError:
            raise UsageError(
                f"--write-default {path}: the file exists; not replaced (add --force to replace it)"
            ) from None
    print(f"rig config: wrote {path}", file=sys.stderr)
    return 0


def default_path() -> Path:
    return Path(__file__).resolve().parent.parent / "default.toml"

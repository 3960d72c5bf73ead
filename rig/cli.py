"""`rig`: one entry point; each subcommand lives in its own module and is imported only when used.

Importing lazily keeps `rig mock` or `rig session` from paying for torch when they do not need it.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "mock": ("rig.commands.mock", "run the mock rig (every device of the simulated world)"),
    "session": ("rig.commands.session", "run an acquisition session"),
    "inspect": ("rig.commands.inspect", "summarise an experiment file"),
    "plot": ("rig.commands.plot", "plot an experiment file"),
    "train": ("rig.commands.train", "train a force-estimation model"),
    "evaluate": ("rig.commands.evaluate", "evaluate a checkpoint on experiments"),
    "serve": ("rig.commands.serve", "live force estimation from the volume stream"),
    "display": ("rig.commands.display", "live force display (web page or terminal)"),
    "bench": ("rig.bench", "run benchmarks and write docs/benchmarks.md"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {n.ljust(width)}  {h}" for n, (_, h) in COMMANDS.items())
    return f"usage: rig <command> [options]\n\ncommands:\n{rows}\n\n`rig <command> -h` for its options."


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"rig: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"rig {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    from rig.config import ConfigError

    try:
        return int(module.run(args) or 0)
    except ConfigError as e:
        print(f"rig {name}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rig {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

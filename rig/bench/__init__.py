"""`rig bench NAME`: run one benchmark (or `all`), print its Markdown, and with --write put it in
docs/benchmarks.md under `## NAME`, with the exact command and the machine it ran on.

Each benchmark is a module `rig.bench.NAME` with add_arguments(parser) and run(args) -> str.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import os
import platform
import re
import shlex
import sys
from pathlib import Path

NAMES = ["hexapod", "ftsensor", "oct", "recorder", "stop", "models", "serve", "session", "kill"]
DEVICE_ONLY = ["cuda"]  # need a GPU: named on their own, never part of `all`
DOC = Path(__file__).resolve().parents[2] / "docs" / "benchmarks.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=NAMES + DEVICE_ONLY + ["all"])
    parser.add_argument("--write", action="store_true", help="update docs/benchmarks.md")
    parser.add_argument("--doc", type=Path, default=DOC, help="the Markdown file to update")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options of the benchmark")


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy

    parts = [cpu, f"{os.cpu_count()} cores", f"Python {platform.python_version()}"]
    parts.append(f"numpy {numpy.__version__}")
    if "torch" in sys.modules:
        parts.append(f"torch {sys.modules['torch'].__version__}")
    return ", ".join(parts)


def write_section(doc: Path, name: str, body: str, command: str) -> None:
    doc.parent.mkdir(parents=True, exist_ok=True)
    text = (
        doc.read_text()
        if doc.exists()
        else "# Benchmarks\n\nWritten by `rig bench NAME --write`.\n"
    )
    when = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    section = (
        f"## {name}\n\nCommand: `{command}`  \nMachine: {machine()}  \nDate: {when}\n\n"
        f"{body.strip()}\n\n"
    )
    pattern = re.compile(rf"^## {re.escape(name)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section, text)
    else:
        text = text.rstrip("\n") + "\n\n" + section
    doc.write_text(text)


def run_one(name: str, rest: list[str], write: bool, doc: Path) -> str:
    module = importlib.import_module(f"rig.bench.{name}")
    parser = argparse.ArgumentParser(prog=f"rig bench {name}")
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    body = module.run(args)
    print(body)
    if write:
        command = shlex.join(["rig", "bench", name, *rest])
        write_section(doc, name, body, command)
    return body


def _own_options(args: argparse.Namespace) -> list[str]:
    """--write and --doc may come after NAME too (`rig bench hexapod --write`); take them out."""
    rest, out = list(args.rest), []
    while rest:
        item = rest.pop(0)
        if item == "--write":
            args.write = True
        elif item == "--doc" and rest:
            args.doc = Path(rest.pop(0))
        elif item.startswith("--doc="):
            args.doc = Path(item.split("=", 1)[1])
        else:
            out.append(item)
    return out


def run(args: argparse.Namespace) -> int:
    rest = _own_options(args)
    names = NAMES if args.name == "all" else [args.name]
    for name in names:
        run_one(name, rest if args.name != "all" else [], args.write, args.doc)
    return 0

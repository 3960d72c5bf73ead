"""`rig oct-adapter`: serve the OCT volume stream from the lab's acquisition code.

The program is `drivers.oct.adapter` (numpy only, so it also runs on an OCT computer without
the rest of the stack as `python -m drivers.oct.adapter`); this is its `rig` name.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from drivers.oct.adapter import add_arguments as adapter_arguments

    adapter_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from drivers.oct.adapter import AdapterError
    from drivers.oct.adapter import run as serve
    from rig.cli import UsageError

    try:
        return serve(args, log=lambda text: print(text, flush=True))
    except AdapterError as e:
        raise UsageError(str(e)) from None

"""The rig for a Bluesky RunEngine (extra `bluesky`): ophyd-async devices and plans.

    from rig.bluesky import RigDevices
    from rig.bluesky.plans import record_experiment

Names load on first use, so `import rig.bluesky` works without the extra; using them without
bluesky and ophyd-async installed raises ImportError naming the extra to install. See
docs/bluesky.md. Nothing here is on the safety path: the latch of rig.protection stays the only
stop path, and these devices only read it and refuse to move while it is set.
"""

from __future__ import annotations

import importlib
from typing import Any

_NAMES = {
    "RigDevices": "rig.bluesky.devices",
    "RigHexapod": "rig.bluesky.devices",
    "HexapodAxis": "rig.bluesky.devices",
    "RigForce": "rig.bluesky.devices",
    "RigVolume": "rig.bluesky.devices",
    "RigLatch": "rig.bluesky.devices",
    "RigExperiment": "rig.bluesky.devices",
    "MoveStopped": "rig.bluesky.devices",
    "LatchTripped": "rig.interactive",
    "RigRuntime": "rig.interactive",
    "record_experiment": "rig.bluesky.plans",
    "ExperimentNotComplete": "rig.bluesky.plans",
}
_SUBMODULES = ("devices", "plans", "documents")
INSTALL_HINT = "pip install 'octforce-rig[bluesky]'"


def _require() -> None:
    missing = []
    for mod in ("bluesky", "ophyd_async"):
        try:
            importlib.import_module(mod)
        except ImportError:
            missing.append(mod.replace("_", "-"))
    if missing:
        raise ImportError(
            f"rig.bluesky needs {' and '.join(missing)}, not installed: {INSTALL_HINT}"
        )


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        _require()
        return importlib.import_module(f"rig.bluesky.{name}")
    module = _NAMES.get(name)
    if module is None:
        raise AttributeError(f"module 'rig.bluesky' has no attribute {name!r}")
    _require()
    return getattr(importlib.import_module(module), name)


__all__ = sorted(_NAMES)

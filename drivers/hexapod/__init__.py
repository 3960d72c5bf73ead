"""PI C-887 hexapod controller (H-820) over GCS 2.0: pure codec, transports, client, driver.

The names below load on first use (PEP 562), so `import drivers.hexapod.codec` (the mocks' way
in) loads the codec alone: no transport, client, driver or thread.
"""

from __future__ import annotations

import importlib

_NAMES = {
    "AXES": "codec",
    "ProtocolError": "errors",
    "GcsClient": "client",
    "GcsError": "client",
    "GcsTimeout": "client",
    "HexapodConnectionLost": "client",
    "HexapodError": "client",
    "StopNotDelivered": "client",
    "Hexapod": "driver",
    "Pose": "driver",
    "WorkspaceError": "driver",
    "as_axes": "driver",
    "ConnectionLost": "transport",
    "WriteTimeout": "transport",
    "open_transport": "transport",
}

__all__ = sorted(_NAMES)


def __getattr__(name: str):
    module = _NAMES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_NAMES})

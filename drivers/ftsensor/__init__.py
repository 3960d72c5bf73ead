"""ATI Net F/T (Nano43) driver: RDT over UDP or the box's CAN protocol, one ForceSensor face.

The names below load on first use (PEP 562), so `import drivers.ftsensor.codec` (the mocks' way
in) loads the codec alone: no client, transport or thread.
"""

from __future__ import annotations

import importlib

_NAMES = {
    "Calibration": "calibration",
    "CodecError": "codec",
    "Status": "codec",
    "decode_status": "codec",
    "ForceSensor": "sensor",
    "FTSensorError": "stream",
    "WrenchSample": "stream",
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

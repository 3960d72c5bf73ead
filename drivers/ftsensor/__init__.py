"""ATI Net F/T (Nano43) driver: RDT over UDP or the box's CAN protocol, one ForceSensor face.

The names below load on first use (PEP 562), so `import drivers.ftsensor.codec` (the mocks' way
in) loads the codec alone: no client, transport or thread.
"""

from __future__ import annotations

from drivers.lazy import lazy_names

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


__getattr__, __dir__ = lazy_names(__name__, _NAMES)

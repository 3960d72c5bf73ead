"""PI C-887 hexapod controller (H-820) over GCS 2.0: pure codec, transports, client, driver.

The names below load on first use (PEP 562), so `import drivers.hexapod.codec` (the mocks' way
in) loads the codec alone: no transport, client, driver or thread.
"""

from __future__ import annotations

from drivers.lazy import lazy_names

_NAMES = {
    "AXES": "codec",
    "ProtocolError": "errors",
    "GcsClient": "client",
    "GcsError": "client",
    "GcsTimeout": "client",
    "HexapodConnectionLost": "client",
    "HexapodError": "client",
    "MotionRefused": "errors",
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


__getattr__, __dir__ = lazy_names(__name__, _NAMES)

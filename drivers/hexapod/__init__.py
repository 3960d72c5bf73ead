"""PI C-887 hexapod controller (H-820) over GCS 2.0: pure codec, transports, client, driver."""

from .client import GcsClient, GcsError, GcsTimeout, HexapodConnectionLost, HexapodError
from .codec import AXES, ProtocolError
from .driver import Hexapod, Pose, WorkspaceError, as_axes
from .transport import ConnectionLost, open_transport

__all__ = [
    "AXES",
    "ConnectionLost",
    "GcsClient",
    "GcsError",
    "GcsTimeout",
    "Hexapod",
    "HexapodConnectionLost",
    "HexapodError",
    "Pose",
    "ProtocolError",
    "WorkspaceError",
    "as_axes",
    "open_transport",
]

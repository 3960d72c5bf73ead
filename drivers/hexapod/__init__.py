"""PI C-887 hexapod controller (H-820) over GCS 2.0: pure codec, transports, client, driver."""

from .client import (
    GcsClient,
    GcsError,
    GcsTimeout,
    HexapodConnectionLost,
    HexapodError,
    StopNotDelivered,
)
from .codec import AXES
from .driver import Hexapod, Pose, WorkspaceError, as_axes
from .errors import ProtocolError
from .transport import ConnectionLost, WriteTimeout, open_transport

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
    "StopNotDelivered",
    "WorkspaceError",
    "WriteTimeout",
    "as_axes",
    "open_transport",
]

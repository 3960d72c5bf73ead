"""A simulated PI C-887 hexapod controller (GCS 2.0) over TCP and a pseudo-terminal."""

from .motion import MotionModel
from .server import HexapodMock

__all__ = ["HexapodMock", "MotionModel"]

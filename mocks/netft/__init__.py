"""Mock ATI Net F/T box (Nano43 SI-36-0.5): UDP RDT, TCP 49151, HTTP XML and CAN."""

from .server import FORCE_RANGE_N, TORQUE_RANGE_NM, NetFTMock, default_wrench

__all__ = ["FORCE_RANGE_N", "TORQUE_RANGE_NM", "NetFTMock", "default_wrench"]

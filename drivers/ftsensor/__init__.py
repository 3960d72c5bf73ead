"""ATI Net F/T (Nano43) driver: RDT over UDP or the box's CAN protocol, one ForceSensor face."""

from .calibration import Calibration
from .codec import CodecError, Status, decode_status
from .sensor import ForceSensor
from .stream import FTSensorError, WrenchSample

__all__ = [
    "Calibration",
    "CodecError",
    "FTSensorError",
    "ForceSensor",
    "Status",
    "WrenchSample",
    "decode_status",
]

"""OCT volume sources: the framed TCP stream of docs/oct-stream.md and replay of recorded files.

Every source follows the FrameGrabber contract (drivers.oct.grabber); a vendor SDK adapter
subclasses FrameGrabber the same way (see docs/oct-stream.md).
"""

from __future__ import annotations

from collections.abc import Mapping

from drivers.oct.grabber import FrameGrabber, OCTConnectionError, OCTError, Volume
from drivers.oct.protocol import ProtocolError
from drivers.oct.replay import ReplayGrabber
from drivers.oct.stream import StreamGrabber

__all__ = [
    "FrameGrabber",
    "OCTConnectionError",
    "OCTError",
    "ProtocolError",
    "ReplayGrabber",
    "StreamGrabber",
    "Volume",
    "from_config",
]


def from_config(section: Mapping) -> FrameGrabber:
    """The grabber the [oct] section names: tcp://host:port streams, replay://PATH replays."""
    url = section["url"]
    if url.startswith("replay://"):
        return ReplayGrabber(url[len("replay://") :], queue_size=section["queue_size"])
    return StreamGrabber.from_config(section)

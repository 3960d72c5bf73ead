"""OCT volume sources: the framed TCP stream of docs/oct-stream.md and replay of recorded files.

Every source follows the FrameGrabber contract (drivers.oct.grabber, a drivers.source
StreamSource); a vendor SDK adapter subclasses FrameGrabber the same way (docs/oct-stream.md).
The names below load on first use (PEP 562), so `import drivers.oct.protocol` (the mocks' way in)
loads the codec alone: no grabber, socket or thread.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from drivers.lazy import lazy_names

if TYPE_CHECKING:
    from drivers.oct.grabber import FrameGrabber

_NAMES = {
    "FrameGrabber": "grabber",
    "OCTConnectionError": "grabber",
    "OCTError": "grabber",
    "Volume": "grabber",
    "ProtocolError": "protocol",
    "ReplayGrabber": "replay",
    "StreamGrabber": "stream",
}

__all__ = sorted([*_NAMES, "from_config"])


__getattr__, __dir__ = lazy_names(__name__, _NAMES)


def from_config(section: Mapping) -> FrameGrabber:
    """The grabber the [oct] section names: tcp://host:port streams, replay://PATH replays."""
    url = section["url"]
    if url.startswith("replay://"):
        from drivers.oct.replay import ReplayGrabber

        return ReplayGrabber(url[len("replay://") :], queue_size=section["queue_size"])
    from drivers.oct.stream import StreamGrabber

    return StreamGrabber.from_config(section)

"""The root of the hexapod driver's errors, shared by the pure codec and the client.

Every error the driver raises is a HexapodError, so a caller (the session, the stop latch) can
catch the driver's failures as one class: a garbled answer from the controller included.
"""

from __future__ import annotations


class HexapodError(RuntimeError):
    """Base of every hexapod driver error."""


class ProtocolError(HexapodError, ValueError):
    """An answer that does not follow GCS framing or cannot be parsed as the expected type.

    Also a ValueError (what it was before the driver had one root), so older callers that catch
    ValueError still do.
    """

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


class MotionRefused(HexapodError):
    """A MOV or MVR not sent because the caller's motion gate was closed when the write lock was
    taken: a stop had been decided, and its #24 may already be on the wire.

    The gate is checked under the same lock that orders #24 with every other write, so a move
    that checked the stop latch a moment before the trip can never reach the controller after
    the stop. Nothing was written; the controller's state is as the stop left it.
    """

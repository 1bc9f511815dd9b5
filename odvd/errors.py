"""The wire layer's exceptions: one root, split into local misuse and faults in what a peer sent."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # an annotation only: odvd.codec imports this module
    from odvd.codec import Envelope

__all__ = ["EncodeError", "FrameError", "OdvdError", "PayloadError", "UnknownMessageError", "WireError"]


class WireError(Exception):
    """Root of every error the wire layer raises."""


class OdvdError(WireError, ValueError):
    """A message specification (.odvd) is invalid.  Names the file, the line and the reason."""

    def __init__(self, source: str, line: int, reason: str) -> None:
        self.source = source
        self.line = line
        self.reason = reason
        super().__init__(f"{source}:{line}: {reason}")


class FrameError(WireError, ValueError):
    """Bytes from a peer are not a valid OD4 frame or payload (bad magic, truncated, malformed protobuf, a
    string field that is not UTF-8).  The only exception any decoder of the wire layer raises for its input."""


class PayloadError(FrameError):
    """An Envelope decoded fine but its payload did not; ``envelope`` holds the Envelope."""

    def __init__(self, message: str, envelope: Envelope) -> None:
        super().__init__(message)
        self.envelope = envelope


class EncodeError(WireError, ValueError):
    """Local misuse: a message cannot be encoded (value out of range, frame over 65507 bytes)."""


class UnknownMessageError(WireError, KeyError):
    """A message name or id is not in the loaded message set."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown message"

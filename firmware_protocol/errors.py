"""Typed errors of the EWB CAN protocol codec."""

from __future__ import annotations


class ProtocolError(Exception):
    """Base class of every protocol codec error."""


class ProtocolDefinitionError(ProtocolError):
    """The DBC does not follow the protocol conventions (CRC/counter layout...)."""


class ProtocolEncodeError(ProtocolError, ValueError):
    """A signal value cannot be encoded (out of range, missing, unknown, not a number)."""

    def __init__(self, message_name: str, signal: str, reason: str,
                 value: object = None, minimum: float | None = None,
                 maximum: float | None = None) -> None:
        self.message_name = message_name
        self.signal = signal
        self.value = value
        self.minimum = minimum
        self.maximum = maximum
        if minimum is not None and maximum is not None:
            reason = f"{reason}; allowed range [{minimum:g}, {maximum:g}]"
        super().__init__(f"{message_name}.{signal}: {reason}")


class DecodeError(ProtocolError):
    """Base class of receive-side errors; carries the offending frame."""

    def __init__(self, text: str, frame_id: int, data: bytes) -> None:
        self.frame_id = frame_id
        self.data = bytes(data)
        super().__init__(text)


class UnknownFrameError(DecodeError):
    """The arbitration ID is not defined in the DBC."""


class LengthError(DecodeError):
    """The frame's data length differs from the DBC DLC."""


class CrcError(DecodeError):
    """The E2E CRC does not match."""

    def __init__(self, text: str, frame_id: int, data: bytes,
                 expected: int, received: int) -> None:
        super().__init__(text, frame_id, data)
        self.expected = expected
        self.received = received

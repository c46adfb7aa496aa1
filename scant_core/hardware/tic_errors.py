"""The Tic driver's exceptions: :class:`TicError` and its kinds (permission, unplugged, timeout,
stall, missing libusb, not found, an error bit, a limit switch, a motion time bound), each worded
as one line naming the device and what to do."""

from __future__ import annotations

from .tic_protocol import TicErrorBits


class TicError(RuntimeError):
    """A Tic problem, worded as one line naming the device and what to do."""


class TicPermissionError(TicError):
    pass


class TicUnpluggedError(TicError):
    pass


class TicTimeoutError(TicError):
    pass


class TicStallError(TicError):
    pass


class LibUsbMissingError(TicError):
    pass


class TicNotFoundError(TicError):
    pass


class TicFaultError(TicError):
    """The Tic reports an error bit."""

    def __init__(self, message: str, bits: TicErrorBits):
        super().__init__(message)
        self.bits = bits


class TicLimitError(TicError):
    """A limit switch is active in the direction of motion."""


class TicMotionTimeoutError(TicError):
    """A move or homing run did not finish within its time bound."""

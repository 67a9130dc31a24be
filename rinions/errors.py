"""One exception family for the whole package."""

from __future__ import annotations


class RinionsError(Exception):
    """Base class of every error Rinions raises on purpose."""


class NativeUnavailable(RinionsError):
    """The C core, or the part of it a concern asked for, is not built; says how to build it."""


class ConfigError(RinionsError, ValueError):
    """A configuration value (file, environment or command line) is wrong; names the key."""


class ShmError(RinionsError, OSError):
    """A shared-memory operation failed; carries the C library's code and text."""

    def __init__(self, message: str, code: int = 0) -> None:
        super().__init__(message)
        self.code = code


class ShmBusy(ShmError):
    """A consistent read was not possible within the retry bound (a writer is mid-frame)."""


class ShmChannelsFull(ShmError):
    """No free network channel is left in the index."""


class ShmArgumentError(ShmError, ValueError):
    """A joint number, channel or UUID argument is out of range or malformed."""


class ProtocolError(RinionsError, ValueError):
    """A datagram does not decode; ``reason`` is a countable short name."""

    def __init__(self, reason: str, message: str = "") -> None:
        super().__init__(message or reason)
        self.reason = reason


class DriverError(RinionsError):
    """An input driver cannot open or run; the message says what to install or fix."""


class DriverOptionError(DriverError, ConfigError):
    """A driver option is unknown or its value is wrong (a usage error: exit status 2)."""


class MotionFileError(RinionsError, ValueError):
    """A motion file is malformed; the message names the file and line."""

    def __init__(self, path: str, line: int | None, message: str) -> None:
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {message}")
        self.path = path
        self.line = line


class RelayError(RinionsError):
    """Joining or keeping a relay session failed; the message says what to check."""


class RelayRefused(RelayError):
    """The relay answered LOGIN or REGIST with a refusal; ``reply`` is the reply code."""

    def __init__(self, message: str, reply: int) -> None:
        super().__init__(message)
        self.reply = reply


class RelayUnreachable(RelayError, TimeoutError):
    """The relay did not answer LOGIN or REGIST within the timeout (server down or blocked)."""

"""One error root for the bench; each error mixes in the matching stdlib type."""
from __future__ import annotations


class HilError(Exception):
    """Root of every error the bench raises on purpose."""


class ConfigError(HilError, ValueError):
    """A bad argument, file or key: the message names it and what was expected. ``field``:
    the run setting at fault (hil.run.settings), by which a campaign names its key."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


class BusOpenError(HilError, OSError):
    """The CAN bus could not be opened: names interface, channel and the fix."""


class BusTimeoutError(HilError, TimeoutError):
    """The node did not answer in time (names the frame that was awaited)."""


class NodeStateError(HilError, RuntimeError):
    """The node reported a state the bench did not expect (e.g. safe)."""


class RecordsError(HilError, OSError):
    """A record could not be written (full or read-only disk); ``metrics`` holds what the
    run measured."""

    def __init__(self, message: str, metrics: dict | None = None):
        super().__init__(message)
        self.metrics = metrics

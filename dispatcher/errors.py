"""The dispatcher's exception tree."""

from __future__ import annotations


class DispatcherError(Exception):
    """Base of every error raised by the dispatcher."""


class ConfigError(DispatcherError):
    """Bad command-line settings; the message says what to use instead."""


class RouteError(DispatcherError):
    """No route could be planned (the planner's message names the cells)."""


class LocationError(DispatcherError):
    """A pickup or drop-off that is not on the course or not reachable; the message says what is valid.
    ``code`` is the rejection code to answer with (invalid_location or unreachable)."""

    def __init__(self, message: str, code: str = "invalid_location", suggestions: tuple[str, ...] = ()):
        self.code = code
        self.suggestions = tuple(suggestions)
        super().__init__(message)


class JournalError(DispatcherError):
    """The ride journal cannot be opened or written; rides cannot be accepted safely."""

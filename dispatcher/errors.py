"""The dispatcher's exception tree."""

from __future__ import annotations


class DispatcherError(Exception):
    """Base of every error raised by the dispatcher."""


class ConfigError(DispatcherError):
    """Bad command-line settings; the message says what to use instead."""


class RouteError(DispatcherError):
    """No route could be planned (the planner's message names the cells)."""


class FitError(RouteError):
    """A route exists but cannot be fitted among the other carts right now. Its cause: ``blocker`` (the cart in
    the way, or None), the blocker's reservation version then (``blocker_version``), and ``free_at`` (wall s) when
    the place where the fit got stuck is clear again (inf: the blocker stays there until it is moved). Retrying
    before that time and before the blocker's reservation changes gives the same answer."""

    def __init__(self, message: str, blocker: str | None = None, blocker_version: int | None = None,
                 free_at: float = float("inf")):
        self.blocker = blocker
        self.blocker_version = blocker_version
        self.free_at = free_at
        super().__init__(message)


class LocationError(DispatcherError):
    """A pickup or drop-off that is not on the course or not reachable; the message says what is valid.
    ``code`` is the rejection code to answer with (invalid_location or unreachable)."""

    def __init__(self, message: str, code: str = "invalid_location", suggestions: tuple[str, ...] = ()):
        self.code = code
        self.suggestions = tuple(suggestions)
        super().__init__(message)


class JournalError(DispatcherError):
    """The ride journal cannot be opened or written; rides cannot be accepted safely."""

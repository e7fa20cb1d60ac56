"""The web server's exception tree."""

from __future__ import annotations


class WebError(Exception):
    """Base of every error raised by :mod:`dispatcher.web`."""


class BadInput(WebError):
    """A browser sent something the page's API cannot use; ``message`` says what (answered 400)."""

    def __init__(self, message: str, field: str | None = None):
        self.field = field
        super().__init__(message)


class SiteUnreachable(WebError):
    """No dispatcher answered (the site router or the dispatcher is down); the page shows it and retries."""

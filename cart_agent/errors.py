"""The cart agent's exception tree."""

from __future__ import annotations


class CartAgentError(Exception):
    """Base of every error raised by the cart agent."""


class ConfigError(CartAgentError):
    """Bad command-line or config-file settings. The message says which and what to use instead."""


class VehicleError(CartAgentError):
    """The vehicle cannot do what was asked (bad path, bad time step)."""

"""The solver's errors: each names what is wrong, for a message a user can act on."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration that cannot describe a table; the message names the key."""


class InputError(ValueError):
    """A bad request to a table (state, stage, method, mode); ``field`` names the culprit."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field

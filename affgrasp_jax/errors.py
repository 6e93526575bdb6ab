"""The error types of bad input: the command line reports these as one clear line, not a traceback."""

from __future__ import annotations


class InputError(ValueError):
    """A value, file or checkpoint given by the user that cannot be used; the message names it."""


class CheckpointError(InputError):
    """A model or training checkpoint that is missing, incomplete, corrupt or does not fit."""

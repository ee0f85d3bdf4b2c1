"""The project's own error types: errors the user can fix (bad input or arguments, a missing or
foreign file, a refused setting, a diverged run), as opposed to bugs.

Each subclasses the built-in type it stands for, so `except ValueError` still catches an
`InputError`. The `ffan` command prints these as one line (exit status 2) and lets any other
exception, a bug, show its traceback.
"""

from __future__ import annotations

__all__ = ["DivergedError", "FfanError", "InputError", "InputTypeError", "MissingFileError"]


class FfanError(Exception):
    """Base of the errors `ffan` reports in one line."""


class InputError(FfanError, ValueError):
    """A bad value: an argument, a config field, an array, a file's contents."""


class InputTypeError(FfanError, TypeError):
    """An input of the wrong type (e.g. integer point clouds)."""


class MissingFileError(FfanError, FileNotFoundError):
    """A file or directory the command needs is not there."""


class DivergedError(FfanError, FloatingPointError):
    """Training produced a non-finite loss."""

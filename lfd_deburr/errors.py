"""Exception types raised by the library.

Every error caused by a caller's input is an :class:`InputError` (a ``ValueError``) whose
``field`` names the offending argument, column or row, so the service can turn it into a
problem+json answer that points at the field.
"""

from __future__ import annotations


class LfdDeburrError(Exception):
    """Base class of every error raised on purpose by lfd-deburr."""


class InputError(LfdDeburrError, ValueError):
    """An argument, file or field is invalid.

    Parameters
    ----------
    field : str
        Name of the offending argument, column, field or row (e.g. ``"t"``, ``"fn[12]"``).
    message : str
        What is wrong, in words a user can act on.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class OutOfRangeError(InputError):
    """A force model was asked, in strict mode, for a force outside its training range."""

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


def input_error_from(
    exc,
    prefix: str = "",
    *,
    separator: str = ".",
    empty: str = "",
    skip_tags=(),
    message=None,
    all_problems: bool = False,
) -> InputError:
    """The :class:`InputError` of a pydantic ``ValidationError`` (the one place for it).

    The field is ``prefix`` + ``separator`` + the dotted location of the first problem
    (``"config.n_basis"``, ``"manifest.json:process.feed_mm_s"``); ``prefix`` alone when
    the location is empty (a model-level check), or ``empty`` if there is no prefix either.

    Parameters
    ----------
    exc : pydantic.ValidationError
        Anything with pydantic's ``errors()`` (pydantic is not imported here).
    prefix : str
        What was validated (``"config"``, a file name).
    separator : str
        Between ``prefix`` and the location: ``"."`` for a key path, ``":"`` after a file.
    empty : str
        The field when both prefix and location are empty.
    skip_tags : collection of str
        Leading location parts to drop: the tag pydantic puts in front for a
        discriminated union (``"deflection.process"`` → ``"process"``).
    message : callable, optional
        ``message(error, loc)`` → the message of the first error (``error`` is pydantic's
        dict, ``loc`` the list of location parts); default pydantic's ``msg``.
    all_problems : bool
        List every problem in the message (``"a.b: msg; c: msg"``), not only the first.

    Returns
    -------
    InputError
    """
    errors = exc.errors()

    def loc_of(error) -> list[str]:
        loc = [str(p) for p in error.get("loc", ())]
        return loc[1:] if loc and loc[0] in skip_tags else loc

    first = errors[0]
    loc = loc_of(first)
    where = ".".join(loc)
    if prefix and where:
        field = f"{prefix}{separator}{where}"
    else:
        field = prefix or where or empty
    if all_problems:
        text = "; ".join(
            f"{'.'.join(loc_of(e)) or '(top level)'}: {e.get('msg', '')}" for e in errors
        )
    elif message is not None:
        text = message(first, loc)
    else:
        text = first.get("msg", str(exc))
    return InputError(field, text)

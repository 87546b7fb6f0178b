"""Untrusted JSON with limits (a manifest): depth, finite numbers, integer size, canonical bytes."""

from __future__ import annotations

import json
import math
import re
from typing import Any

from lfd_deburr.errors import InputError

__all__ = [
    "MAX_JSON_DEPTH",
    "MAX_JSON_INT_DIGITS",
    "canonical_json",
    "check_json_value",
    "parse_json",
]

#: JSON limits of a manifest: nesting depth, digits of an integer.
MAX_JSON_DEPTH = 32
MAX_JSON_INT_DIGITS = 30


def canonical_json(data: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, no spaces): equal content, equal bytes."""
    return json.dumps(
        data, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


class _Bad:
    """A refused JSON literal, kept in place so its path can be named."""

    def __init__(self, message: str):
        self.message = message


def _bad_constant(name: str):
    return _Bad(f"{name} is not a number JSON allows (finite numbers only)")


def _checked_float(text: str):
    value = float(text)
    if not math.isfinite(value):
        return _Bad(f"{text[:40]} overflows to infinity (largest is about 1.8e308)")
    return value


def _checked_int(text: str):
    digits = len(text.lstrip("-"))
    if digits > MAX_JSON_INT_DIGITS:
        return _Bad(f"an integer of {digits} digits (at most {MAX_JSON_INT_DIGITS})")
    return int(text)


def _json_depth(text: str) -> int:
    """Deepest nesting of ``[`` / ``{`` outside strings (no recursion, so no RecursionError)."""

    depth = deepest = 0
    for m in re.finditer(r'"(?:[^"\\]|\\.)*"|[\[\]{}]', text):
        c = m.group()
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
    return deepest


def _where(path: list) -> str:
    return ".".join(str(p) for p in path)


def check_json_value(data: Any, label: str, max_depth: int = MAX_JSON_DEPTH) -> None:
    """Refuse a parsed JSON-like value that nests deeper than ``max_depth``, holds a
    non-finite float, an integer of more than :data:`MAX_JSON_INT_DIGITS` digits or a
    refused literal.

    Raises
    ------
    InputError
        Field ``"<label>:<path.to.value>"``.
    """
    stack: list[tuple[Any, list[Any], int]] = [(data, [], 1)]  # (value, path, depth)
    while stack:
        value, path, depth = stack.pop()
        if isinstance(value, (dict, list)):
            if depth > max_depth:
                raise InputError(
                    f"{label}:{_where(path)}" if path else label,
                    f"nested deeper than {max_depth} levels",
                )
            items = value.items() if isinstance(value, dict) else enumerate(value)
            for k, v in items:
                stack.append((v, path + [k], depth + 1))
        elif isinstance(value, _Bad):
            raise InputError(f"{label}:{_where(path)}" if path else label, value.message)
        elif isinstance(value, float) and not math.isfinite(value):
            raise InputError(
                f"{label}:{_where(path)}" if path else label,
                f"must be a finite number, got {value}",
            )
        elif (
            isinstance(value, int)
            and not isinstance(value, bool)
            and abs(value) >= 10**MAX_JSON_INT_DIGITS
        ):
            raise InputError(
                f"{label}:{_where(path)}" if path else label,
                f"an integer of more than {MAX_JSON_INT_DIGITS} digits",
            )


def parse_json(source: str | bytes, label: str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Parse untrusted JSON text with limits.

    Refused, naming the place (``"<label>:meta.a.b"``): nesting deeper than ``max_depth``,
    ``NaN`` / ``Infinity`` literals, numbers that overflow to infinity (``1e309``) and
    integers of more than :data:`MAX_JSON_INT_DIGITS` digits.

    Raises
    ------
    InputError
        Field ``label`` for text that is not JSON or nests too deep, else the value's path.
    """
    if isinstance(source, (bytes, bytearray)):
        try:
            source = bytes(source).decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise InputError(label, f"not valid JSON ({exc})") from None
    depth = _json_depth(source)
    if depth > max_depth:
        raise InputError(label, f"nested {depth} levels deep, at most {max_depth}")
    try:
        data = json.loads(
            source, parse_constant=_bad_constant, parse_float=_checked_float, parse_int=_checked_int
        )
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise InputError(label, f"not valid JSON ({exc})") from None
    check_json_value(data, label, max_depth)
    return data

"""Reading and quoting the values of a task file.

One number parser for every number a task gives (coordinates, times, links, weights, joint
angles and stage parameters), so ``1e-12`` — which YAML 1.1 reads as a *string* because it
has no dot — and fractions like ``6/15`` are numbers everywhere.  And one way to quote a bad
value in an error message: a short prefix, never the whole value (a value can be megabytes
of text, or a structure of shared aliases whose full ``repr`` would not fit in memory).
"""

from __future__ import annotations

import math
import numbers
import re
import reprlib
from fractions import Fraction
from typing import Any

SHOWN_CHARS = 40  # longest quotation of a bad value in an error message

_DECIMAL = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_SPECIAL = re.compile(r"[+-]?\.?(?:nan|inf|infinity)", re.IGNORECASE)  # YAML's .nan, .inf
_FRACTION = re.compile(r"([+-]?\d+)/(\d+)")  # integers, like Fraction("6/15")
_LONGEST_NUMBER = 100  # characters of a number written as text

_repr = reprlib.Repr()
_repr.maxlevel, _repr.maxlist, _repr.maxtuple, _repr.maxdict = 2, 4, 4, 4
_repr.maxstring, _repr.maxother, _repr.maxlong = SHOWN_CHARS, SHOWN_CHARS, SHOWN_CHARS


def shown(value: Any) -> str:
    """``repr(value)`` cut to about :data:`SHOWN_CHARS` characters, on one line.

    Built by :mod:`reprlib`, which never looks deeper than two levels nor at more than four
    items of a collection, so quoting costs the same for any value."""
    text = _repr.repr(value)
    return text if len(text) <= SHOWN_CHARS else text[:SHOWN_CHARS - 3] + "..."


def parse_number(value: object) -> float:
    """A float from a number, a number written as text (``"1e-12"``, ``".5"``) or a fraction
    (``"6/15"``); raise ValueError otherwise.

    Not necessarily finite: ``.nan``, ``.inf`` and ``1e400`` (text that overflows) come out
    as NaN or ±inf, for the caller to refuse with the field's name.  Text longer than 100
    characters is not a number."""
    if isinstance(value, bool):
        raise ValueError(f"expected a number, got {shown(value)}")
    if isinstance(value, numbers.Integral):
        try:
            return float(value)
        except OverflowError:
            return math.inf if value > 0 else -math.inf
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, str) and len(value) <= _LONGEST_NUMBER:
        text = value.strip()
        if _DECIMAL.fullmatch(text) or _SPECIAL.fullmatch(text):
            return float(text.replace(".", "", 1) if _SPECIAL.fullmatch(text) else text)
        m = _FRACTION.fullmatch(text)
        if m:
            num, den = int(m.group(1)), int(m.group(2))
            if den == 0:
                raise ValueError(f"expected a number, got {shown(value)} (a division by zero)")
            try:
                return float(Fraction(num, den))
            except OverflowError:
                return math.inf if num > 0 else -math.inf
    raise ValueError(f"expected a number or a fraction like 6/15, got {shown(value)}")


def key_text(key: Any) -> str:
    """A mapping key as part of a field name: itself if it is a short plain word, else
    quoted (a key can be any YAML value, including text with line breaks)."""
    if isinstance(key, str) and re.fullmatch(r"[A-Za-z0-9_.-]{1,40}", key):
        return key
    return shown(key)


def number_text(v: float) -> str:
    """A limit or a value as the README writes numbers: ``1e-6``, ``0.25``, ``1000``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return shown(v)
    if isinstance(v, numbers.Integral):
        return str(int(v)) if abs(int(v)) < 10**16 else f"{float(v):.3g}".replace("e+", "e")
    text = f"{float(v):.6g}"
    return re.sub(r"e([+-])0*(?=\d)", r"e\1", text).replace("e+", "e")

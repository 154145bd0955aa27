"""PrusaSlicer's option values: their types, their text form in an INI, read and written.

``prusaslicer_options.json`` holds every option PrusaSlicer 2.5 declares, with its type
(``coFloat``, ``coInts``, ``coFloatOrPercent``, ...) and the default ``prusa-slicer --save``
writes. A value is read from its INI text once (:func:`parse_value`) into a :class:`Option`
(the type and a Python value: a number, a string, a bool, a point, or a list of them for a
per-extruder vector) and written back (:func:`Option.text`, :func:`Option.element_text`) as
PrusaSlicer writes it: numbers as C++'s ``ostream << double`` (six significant digits),
strings C-escaped (``\\n`` for a newline), vectors of strings quoted and ``;``-separated.
Pure functions, no I/O but the table.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

_TABLE = Path(__file__).with_name("prusaslicer_options.json")


@lru_cache(maxsize=1)
def option_table() -> dict[str, tuple[str, str | None]]:
    """key -> (PrusaSlicer type, default INI text or None)."""
    data = json.loads(_TABLE.read_text(encoding="utf-8"))
    return {key: (kind, default) for key, (kind, default) in data["options"].items()}


@lru_cache(maxsize=1)
def _aliases() -> dict[str, str]:
    return json.loads(_TABLE.read_text(encoding="utf-8"))["aliases"]


def canonical_key(key: str) -> str:
    """An obsolete key's option (PrusaSlicer's aliases: ``external_fill_pattern`` sets
    ``bottom_fill_pattern``, the first option in name order that has it as an alias)."""
    return key if key in option_table() else _aliases().get(key, key)


def option_type(key: str) -> str:
    """The key's PrusaSlicer type; a key PrusaSlicer does not declare is a string."""
    return option_table().get(key, ("coString", None))[0]


VECTOR_KINDS = frozenset({"coFloats", "coInts", "coBools", "coStrings", "coPercents", "coPoints"})


class OptionValueError(ValueError):
    """An INI value that is not of its key's type (one line)."""


def number_text(value: float) -> str:
    """A double as C++'s default ``ostream`` writes it (``%g``, six significant digits)."""
    if value == 0:
        return "0"
    text = f"{value:.6g}"
    return text


def unescape_string(text: str) -> str:
    """PrusaSlicer's ``unescape_string_cstyle``: ``\\n`` a newline, ``\\r`` a carriage
    return, ``\\t`` a tab, any other ``\\c`` the character ``c``."""
    out, i = [], 0
    while i < len(text):
        c = text[i]
        if c == "\\" and i + 1 < len(text):
            i += 1
            c = {"n": "\n", "r": "\r", "t": "\t"}.get(text[i], text[i])
        out.append(c)
        i += 1
    return "".join(out)


def escape_string(text: str) -> str:
    """The inverse of :func:`unescape_string` (``escape_string_cstyle``)."""
    return (text.replace("\\", "\\\\").replace("\n", "\\n").replace("\r", "\\r"))


def split_strings(text: str) -> list[str] | None:
    """PrusaSlicer's ``unescape_strings_cstyle``: ``"a";"b c";d`` -> ``['a', 'b c', 'd']``
    (a value in quotes C-escaped, one without up to the next ``;``, blanks before each
    skipped); None where the text is malformed (an open quote, text after a closing one)."""
    out: list[str] = []
    i, n = 0, len(text)
    while i < n:
        while i < n and text[i] in " \t":
            i += 1
        if i == n:
            break
        buf = []
        if text[i] == '"':
            i += 1
            closed = False
            while i < n:
                c = text[i]
                if c == '"':
                    closed = True
                    i += 1
                    break
                if c == "\\":
                    i += 1
                    if i == n:
                        return None
                    c = {"n": "\n", "r": "\r", "t": "\t"}.get(text[i], text[i])
                buf.append(c)
                i += 1
            if not closed:
                return None
            while i < n and text[i] in " \t":
                i += 1
            if i < n and text[i] != ";":
                return None
        else:
            while i < n and text[i] != ";":
                buf.append(text[i])
                i += 1
        out.append("".join(buf))
        if i < n:           # the ';'
            i += 1
            if i == n:
                out.append("")
    return out


def join_strings(values: list[str]) -> str:
    """The inverse of :func:`split_strings` (``escape_strings_cstyle``)."""
    def one(value: str) -> str:
        if value and not any(c in value for c in ' ;"\\\n\r\t'):
            return value
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return ";".join(one(v) for v in values)


@dataclass(frozen=True)
class Option:
    """One option's value: ``kind`` is PrusaSlicer's type; ``value`` a float, int, bool, str,
    ``(x, y)``, ``(number, is_percent)`` for a float-or-percent, or a tuple of those for a
    vector type (``co...s``); None in a vector is PrusaSlicer's ``nil``."""
    kind: str
    value: Any

    @property
    def is_vector(self) -> bool:
        return self.kind in VECTOR_KINDS

    def element_text(self, item: Any) -> str:
        """One value (a scalar's, or a vector's element) as PrusaSlicer writes it."""
        base = self.kind[:-1] if self.is_vector else self.kind
        if item is None:
            return "nil"
        if base == "coBool":
            return "1" if item else "0"
        if base == "coInt":
            return str(item)
        if base == "coFloat":
            return number_text(item)
        if base == "coPercent":
            return number_text(item) + "%"
        if base == "coFloatOrPercent":
            return number_text(item[0]) + ("%" if item[1] else "")
        if base == "coPoint":
            return f"{number_text(item[0])}x{number_text(item[1])}"
        return item         # coString, coEnum

    def text(self) -> str:
        """The whole value as an INI line holds it."""
        if self.kind == "coStrings":
            return join_strings(list(self.value))
        if self.is_vector:
            return ",".join(self.element_text(item) for item in self.value)
        if self.kind == "coString":
            return escape_string(self.value)
        return self.element_text(self.value)


_LEADING_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _number(text: str, key: str) -> float:
    """A number as C++'s ``istream >> double`` reads it: the longest number the text
    starts with (PrusaSlicer takes ``30;30`` as 30)."""
    m = _LEADING_NUMBER.match(text.strip())
    if not m:
        raise OptionValueError(f"{key} = {text!r}: expected a number")
    value = float(m.group())
    if value != value or value in (float("inf"), float("-inf")):
        raise OptionValueError(f"{key} = {text!r}: expected a finite number")
    return value


def _element(base: str, text: str, key: str) -> Any:
    text = text.strip()
    if text == "nil":
        return None
    if base == "coBool":
        if text not in ("0", "1", "true", "false"):
            raise OptionValueError(f"{key} = {text!r}: expected 0 or 1")
        return text in ("1", "true")
    if base == "coInt":
        number = _number(text, key)
        if not number.is_integer():
            raise OptionValueError(f"{key} = {text!r}: expected an integer")
        return int(number)
    if base == "coFloat":
        return _number(text, key)
    if base == "coPercent":
        return _number(text.removesuffix("%"), key)
    if base == "coFloatOrPercent":
        percent = text.endswith("%")
        return (_number(text.removesuffix("%"), key), percent)
    if base == "coPoint":
        x, sep, y = text.partition("x")
        if not sep:
            raise OptionValueError(f"{key} = {text!r}: expected a point XxY")
        return (_number(x, key), _number(y, key))
    return text


def parse_value(key: str, text: str) -> Option:
    """``key``'s INI text as an :class:`Option` of its type (:class:`OptionValueError`: not
    of that type)."""
    kind = option_type(key)
    if kind == "coString":
        return Option(kind, unescape_string(text))
    if kind == "coEnum":
        return Option(kind, text.strip())
    if kind == "coStrings":
        items = split_strings(text)
        if items is None:
            raise OptionValueError(f"{key} = {text!r}: expected strings in quotes, "
                                   f"separated by ';'")
        return Option(kind, tuple(items))
    if kind in VECTOR_KINDS:
        base = kind[:-1]
        parts = [] if not text.strip() else text.split(",")
        return Option(kind, tuple(_element(base, part, key) for part in parts))
    return Option(kind, _element(kind, text, key))


def default_option(key: str) -> Option | None:
    """PrusaSlicer's default for ``key`` (None: it writes none)."""
    kind, default = option_table().get(key, ("coString", None))
    if default is None:
        return None
    return parse_value(key, default)

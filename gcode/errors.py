"""The two kinds of error (see STYLE.md).

:class:`InputError` is the user's: a broken file, a model that does not fit,
a bad option. Its message is one line that names the file and what is wrong;
the CLI prints it and exits 2, the daemon fails that one job and carries on.
Anything else is a bug and keeps its traceback.

What a message may carry of the user's own text is said here too:
:func:`quote` (a value, cut short) and :func:`safe_text` (a name or a string
from a file, as one printable line).
"""

import reprlib
import unicodedata


class InputError(ValueError):
    """Bad input: one line, shown to the user as is."""

    exit_status = 2


# A value quoted in an error: short, whatever its size or depth (YAML aliases
# can make a small file's value exponentially large).
_QUOTE = reprlib.Repr()
_QUOTE.maxstring = _QUOTE.maxother = 60
_QUOTE.maxlist = _QUOTE.maxtuple = _QUOTE.maxdict = _QUOTE.maxset = 6
_QUOTE.maxlevel = 3
MAX_QUOTE_CHARS = 160


def quote(value) -> str:
    """``repr(value)`` cut short: at most 60 characters of a string, 6 items
    and 3 levels of a container, 160 characters in all, so a message quoting a
    user's value stays one short line however large the value is."""
    text = _QUOTE.repr(value)
    return text if len(text) <= MAX_QUOTE_CHARS else text[:MAX_QUOTE_CHARS - 3] + "..."


def safe_text(text: str) -> str:
    """``text`` as one printable line, safe to put into G-code, a log line, a
    header or a file name: every control or format character (newlines, tabs,
    escape sequences, bidirectional overrides), line and paragraph separator,
    lone surrogate (an undecodable byte of a file name) and private or
    unassigned code point becomes ``_``; other blanks become a space. Never
    longer than ``text`` in characters or in UTF-8 bytes.

    The one rule for strings from a file name, a sidecar or a model: the G-code
    writer, the job store's reasons, the daemon's log lines and the claimed
    file names all go through it.
    """
    if text.isprintable():
        return text
    out = []
    for char in text:
        if char.isprintable():
            out.append(char)
        elif unicodedata.category(char) == "Zs":
            out.append(" ")
        else:
            out.append("_")
    return "".join(out)

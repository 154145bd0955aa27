"""Write docs/configuration.md from the typed settings; never edit that page by hand.

    python docs/make_config_reference.py          # rewrite docs/configuration.md
    python docs/make_config_reference.py --check  # exit 1 if it is stale

Walks the fields of :class:`daemon.config.Config`: a dataclass field is a section
(``printer:``, ``serial:``, ...), a tuple of dataclasses is a list (``printers:``).
Each section becomes one table (key, default, allowed, meaning) read from the
field metadata of :func:`gcode.settings.setting`; the allowed values are worded as
the loader's one-line errors word them, the defaults as a profile writes them.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
import textwrap
import typing
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))   # document this tree's settings, not an installed copy

from daemon.config import Config, _describe, _yaml_scalar  # noqa: E402

PAGE = REPO / "docs" / "configuration.md"

KINDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
         tuple[str, ...]: "a list of strings"}

HEADER = """\
# Configuration reference

Generated from the typed settings by `python docs/make_config_reference.py` (`--check` tells
whether this page is current); to change a line, change the setting's `doc=` or bounds in the
code and run the script again.

A profile is YAML, one mapping per section; `config/default.yaml` is the built-in default written
out (`slicerd config` prints the effective profile, `--config FILE` or a shipped name such as
`paper` picks one, `--set section.key=value` overrides a key). Every key is checked once at
start-up into frozen typed objects: an unknown key, a wrong type or an out-of-range value is a
one-line error naming the key, the value and what is allowed (the *allowed* column below, in the
error's words). What the keys do is explained on the area pages (see [the index](README.md)).
"""

# what the field metadata cannot say about a list section
LIST_NOTES = {
    "printers": "A list, one mapping per printer; `name` is required and unique. What the "
                "list does, and what runs without it: [Printers](daemon.md#printers).",
}


def sections() -> list[tuple[str, type, bool]]:
    """``(name, settings class, is a list)`` for every section of a profile, in order."""
    found = []
    for name, hint in typing.get_type_hints(Config).items():
        if dataclasses.is_dataclass(hint):
            found.append((name, hint, False))
            continue
        items = [arg for option in typing.get_args(hint) for arg in typing.get_args(option)]
        item = next((arg for arg in items if dataclasses.is_dataclass(arg)), None)
        if item is not None:
            found.append((name, item, True))
    return found


def cell(text: str) -> str:
    return text.replace("|", "\\|")


def markdown(text: str) -> str:
    """reST markup of a docstring as Markdown: ``x`` and :class:`x` become `x`."""
    text = re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def intro(cls: type) -> str:
    doc = cls.__doc__ or ""
    if doc.startswith(f"{cls.__name__}("):   # the signature dataclasses put there
        return ""
    return markdown(inspect.cleandoc(doc))


def table(name: str, cls: type, is_list: bool) -> list[str]:
    hints = typing.get_type_hints(cls)
    lines = [f"## `{name}:`", ""]
    text = (LIST_NOTES.get(name) if is_list else None) or intro(cls)
    if text:
        lines += [textwrap.fill(text, 100) if "\n" not in text else text, ""]
    lines += ["| key | default | allowed | meaning |", "| --- | --- | --- | --- |"]
    long_defaults = []
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata)
        default = f.default
        if isinstance(default, str) and "\n" in default:
            long_defaults.append((f.name, default))
            shown = "below"
        else:
            shown = f"`{cell(_yaml_scalar(default))}`"
        allowed = _describe(meta, KINDS.get(hints[f.name], str(hints[f.name])))
        lines.append(f"| `{f.name}` | {shown} | {cell(allowed)} | {cell(meta.get('doc', ''))} |")
    for key, default in long_defaults:
        lines += ["", f"Default `{key}`:", "", "```gcode", default, "```"]
    lines.append("")
    return lines


def render() -> str:
    lines = [HEADER]
    for name, cls, is_list in sections():
        lines += table(name, cls, is_list)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help=f"exit 1 if {PAGE.relative_to(REPO)} differs from the settings")
    args = parser.parse_args(argv)
    text = render()
    current = PAGE.read_text(encoding="utf-8") if PAGE.exists() else ""
    if args.check:
        if current != text:
            print(f"{PAGE.relative_to(REPO)} is stale: run python docs/make_config_reference.py",
                  file=sys.stderr)
            return 1
        return 0
    if current != text:
        PAGE.write_text(text, encoding="utf-8")
        print(f"wrote {PAGE.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

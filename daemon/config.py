"""Load a profile once into frozen typed objects.

A profile is YAML with one mapping per section (``printer:``, ``optimizer:``,
...). Every key is checked against the dataclass that declares it: an unknown
key, a wrong type or an out-of-range value raises :class:`ConfigError` with one
line naming the key, the value and what is allowed. Defaults are the
dataclass defaults, which equal ``config/default.yaml`` (a test keeps them in
step). ``overrides`` are ``section.key=value`` strings, values parsed as YAML.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable

import yaml

from gcode.errors import quote
from gcode.settings import (GcodeSettings, MeshSettings, ObjectiveSettings, OptimizerSettings,
                            PrinterSettings, SettingsError, SlicerSettings, SupportSettings,
                            ToolpathSettings)
from gcode.placeholders import TEMPLATE_KEYS, PlaceholderError, check_templates
from daemon.link.protocol import clean_command, temperature_problem
from daemon.settings import DaemonSettings, PrinterEntry, SerialSettings, check_ports


class ConfigError(ValueError):
    """A user error in a profile or an override: one line, shown as is."""


def _q(value: Any) -> str:
    """``repr(value)``, cut short (:func:`gcode.errors.quote`)."""
    return quote(value)


def _key(key: Any) -> str:
    """A key as written (a string without its quotes), cut short."""
    return _q(key)[1:-1] if isinstance(key, str) else _q(key)


# What yaml.safe_load raises for a file it cannot read into data, beside
# YAMLError: a bad date (2001-02-30), an integer of more than 4300 digits or a
# bad !!int (ValueError), nesting thousands deep (RecursionError).
_YAML_VALUE_ERRORS = (ValueError, OverflowError, RecursionError)

# How much a profile may hold once its aliases are expanded, and how deep.
PROFILE_MAX_NODES = 100_000
PROFILE_MAX_DEPTH = 32


class YamlUnreadable(ValueError):
    """YAML that :func:`read_yaml` cannot read into data: ``where`` (``" line
    N"`` or empty) and ``problem``, one short line."""

    def __init__(self, where: str, problem: str):
        super().__init__(problem)
        self.where, self.problem = where, problem

    def message(self, name: str) -> str:
        """``'NAME: line N: problem'`` (``'NAME: problem'`` without a line)."""
        return f"{name}:{self.where}: {self.problem}" if self.where else f"{name}: {self.problem}"


def read_yaml(text: str, *, max_nodes: int = PROFILE_MAX_NODES,
              max_depth: int = PROFILE_MAX_DEPTH, what: str = "document") -> Any:
    """``yaml.safe_load(text)`` for a document that holds at most
    ``max_nodes`` values (scalars and collections, every alias counted as
    what it stands for) nested at most ``max_depth`` deep; anything it cannot
    read is :class:`YamlUnreadable`, never a traceback.

    The size is counted on the parser's event stream before anything is built
    (the parser keeps a stack of its own; building is recursive), so neither an
    alias bomb (a few hundred bytes that expand to millions of values) nor
    brackets nested thousands deep get that far.
    """
    def mark_line(mark) -> str:
        return f" line {mark.line + 1}" if mark is not None else ""

    try:
        sizes: dict[str, int] = {}          # anchor -> the values it stands for
        open_at: list[tuple[int, str | None]] = []     # collections open: (count, anchor)
        count = 0
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            if isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
                open_at.append((count, event.anchor))
                count += 1
                if len(open_at) > max_depth:
                    raise YamlUnreadable(mark_line(event.start_mark),
                                         f"nested deeper than {max_depth} levels; a {what} "
                                         f"is not that deep")
            elif isinstance(event, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
                start, anchor = open_at.pop()
                if anchor is not None:
                    sizes[anchor] = count - start
            elif isinstance(event, yaml.ScalarEvent):
                count += 1
                if event.anchor is not None:
                    sizes[event.anchor] = 1
            elif isinstance(event, yaml.AliasEvent):
                count += sizes.get(event.anchor, 1)
            else:
                continue
            if count > max_nodes:
                raise YamlUnreadable(mark_line(event.start_mark),
                                     f"more than {max_nodes} values once its aliases are "
                                     f"expanded; a {what} holds far fewer")
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        said = [getattr(exc, "context", None), getattr(exc, "problem", None)]
        raise YamlUnreadable(mark_line(mark), "not valid YAML: " + (
            "; ".join(text for text in said if text) or quote(str(exc))[1:-1])) from None
    except RecursionError:
        raise YamlUnreadable("", f"nested too deeply; a {what} is not that deep") from None
    except (ValueError, OverflowError) as exc:
        if isinstance(exc, YamlUnreadable):
            raise
        if "integer string conversion" in str(exc):     # Python's guard on int("9" * 5000)
            raise YamlUnreadable("", f"an integer of more than {sys.get_int_max_str_digits()} "
                                     f"digits; no setting takes one") from None
        raise YamlUnreadable("", f"not valid YAML: {quote(str(exc))[1:-1]}") from None


def _yaml_error(path: Any, exc: YamlUnreadable) -> ConfigError:
    """The one-line error for a profile YAML could not read."""
    return ConfigError(exc.message(f"config {path}"))


@dataclass(frozen=True)
class Config:
    printer: PrinterSettings = PrinterSettings()
    mesh: MeshSettings = MeshSettings()
    objective: ObjectiveSettings = ObjectiveSettings()
    optimizer: OptimizerSettings = OptimizerSettings()
    slicer: SlicerSettings = SlicerSettings()
    support: SupportSettings = SupportSettings()
    toolpaths: ToolpathSettings = ToolpathSettings()
    gcode: GcodeSettings = GcodeSettings()
    serial: SerialSettings = SerialSettings()
    daemon: DaemonSettings = DaemonSettings()
    # None: no ``printers:`` list, one printer from the serial section;
    # () : ``printers: []``, slice only.
    printers: tuple[PrinterEntry, ...] | None = None
    source: str = "built-in default"

    def printer_entries(self) -> tuple[PrinterEntry, ...]:
        """The printers to drive: the list, or one named 'printer' from ``serial``."""
        if self.printers is None:
            return (PrinterEntry(name="printer", port=self.serial.port, baud=self.serial.baud,
                                 auto_start=self.serial.port == "virtual"),)
        return self.printers


def _describe(meta: dict, kind: str) -> str:
    parts = [kind]
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    if meta.get("above") is not None:
        parts.append(f"> {meta['above']:g}")
    if meta.get("min") is not None:
        parts.append(f">= {meta['min']:g}")
    if meta.get("max") is not None:
        parts.append(f"<= {meta['max']:g}")
    return " ".join(parts)


def _coerce(key: str, value: Any, ftype: Any, meta: dict) -> Any:
    kind = {bool: "true or false", int: "an integer", float: "a number",
            str: "a string"}.get(ftype, str(ftype))
    given = value
    if typing.get_origin(ftype) is tuple:       # tuple[str, ...]: a list of strings
        items = [value] if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)) or not all(isinstance(i, str) for i in items):
            raise ConfigError(f"config: {key} = {_q(given)}: expected a list of strings")
        return tuple(items)

    def fail() -> typing.NoReturn:
        raise ConfigError(f"config: {key} = {_q(given)}: expected {_describe(meta, kind)}")

    if ftype in (int, float) and isinstance(value, str):
        # YAML 1.1 reads 1e-5 (no dot) as a string; take numbers written that way
        try:
            value = float(value) if ftype is float else int(value)
        except ValueError:
            fail()

    if ftype is bool:
        if not isinstance(value, bool):
            fail()
        return value
    if ftype is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                fail()
    elif ftype is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        try:
            value = float(value)
        except OverflowError:       # an integer beyond any float (1e309 written out)
            fail()
        if value != value or value in (float("inf"), float("-inf")):
            fail()
    elif ftype is str:
        choices = meta.get("choices") or ()
        if isinstance(value, bool) and "on" in choices and "off" in choices:
            value = "on" if value else "off"       # YAML 1.1 reads a bare on/off as a bool
        if not isinstance(value, str):
            fail()
        if meta.get("choices") and value not in meta["choices"]:
            fail()
        return value
    else:  # pragma: no cover - a settings class declared a type we do not handle
        raise TypeError(f"{key}: unsupported setting type {ftype!r}")
    if meta.get("above") is not None and not value > meta["above"]:
        fail()
    if meta.get("min") is not None and value < meta["min"]:
        fail()
    if meta.get("max") is not None and value > meta["max"]:
        fail()
    return value


def _build_section(name: str, cls: type, raw: Any, base: Any) -> Any:
    if raw is None:
        return base
    if not isinstance(raw, dict):
        raise ConfigError(f"config: {name} = {_q(raw)}: expected a mapping of keys")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    values = {}
    for key, value in raw.items():
        if key not in known:
            allowed = ", ".join(sorted(known))
            raise ConfigError(f"config: unknown key {name}.{_key(key)}; {name} takes: {allowed}")
        values[key] = _coerce(f"{name}.{key}", value, hints[key], dict(known[key].metadata))
    section = dataclasses.replace(base, **values)
    check = getattr(section, "check", None)
    if check is not None:
        try:
            check()
        except SettingsError as exc:
            raise ConfigError(f"config: {exc}") from None
    return section


_SECTIONS = {name: cls for name, cls in typing.get_type_hints(Config).items()
             if name not in ("source", "printers")}
_LISTS = ("printers",)


def _build_printers(raw: Any, source: str) -> tuple[PrinterEntry, ...]:
    if not isinstance(raw, list):
        raise ConfigError(f"config: printers = {_q(raw)}: expected a list of printer entries "
                          f"(name, port, baud, profile)")
    entries = []
    for index, item in enumerate(raw):
        if not isinstance(item, dict):
            raise ConfigError(f"config: printers[{index}] = {_q(item)}: expected a mapping "
                              f"with name, port, baud, profile")
        if "name" not in item:
            raise ConfigError(f"config: printers[{index}]: missing key name")
        entry = _build_section(f"printers[{index}]", PrinterEntry, item, PrinterEntry())
        if "auto_start" not in item:        # a virtual printer has no bed to clear
            entry = dataclasses.replace(entry, auto_start=entry.port == "virtual")
        if entry.name in {e.name for e in entries}:
            raise ConfigError(f"config: printers[{index}].name = {entry.name!r}: "
                              f"used by an earlier printer")
        entries.append(entry)
    try:
        check_ports(entries)
    except SettingsError as exc:
        raise ConfigError(f"config: {exc}") from None
    return tuple(entries)


def parse_override(text: str) -> tuple[str, str, Any]:
    """``'optimizer.seed=3'`` -> ``('optimizer', 'seed', 3)``."""
    if "=" not in text:
        raise ConfigError(f"--set {_q(text)}: expected section.key=value")
    path, _, raw_value = text.partition("=")
    section, dot, key = path.strip().partition(".")
    if not dot or not key or "." in key:
        raise ConfigError(f"--set {_q(text)}: expected section.key=value, e.g. optimizer.seed=3")
    try:
        value = yaml.safe_load(raw_value) if raw_value.strip() else ""
    except (yaml.YAMLError, *_YAML_VALUE_ERRORS):
        value = raw_value       # not YAML: the text as it is (a string setting takes it)
    return section, key, value


def build_config(data: Any, overrides: Iterable[str] = (), source: str = "built-in default",
                 base: Config | None = None) -> Config:
    """Validate a parsed YAML document (plus overrides) into a :class:`Config`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"config {source}: expected a mapping of sections, got {_q(data)}")
    merged: dict[str, dict] = {}
    overridden: list[tuple[str, str]] = []
    base = base or Config()
    printers = base.printers
    for section, raw in data.items():
        if section in _LISTS:
            printers = _build_printers(raw, source)
            continue
        if section not in _SECTIONS:
            allowed = ", ".join((*_SECTIONS, *_LISTS))
            raise ConfigError(f"config {source}: unknown section {_q(section)}; sections are: {allowed}")
        if raw is not None and not isinstance(raw, dict):
            raise ConfigError(f"config: {section} = {_q(raw)}: expected a mapping of keys")
        merged[section] = dict(raw or {})
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in _SECTIONS:
            allowed = ", ".join(_SECTIONS)
            raise ConfigError(f"--set {_q(text)}: unknown section {_q(section)}; sections are: {allowed}")
        merged.setdefault(section, {})[key] = value
        overridden.append((section, key))
    built = {name: _build_section(name, cls, merged.get(name), getattr(base, name))
             for name, cls in _SECTIONS.items()}
    _tie_overhang_angle(built, data, overridden)
    _check_temperatures(built["printer"], built["gcode"])
    _check_prusaslicer_templates(built["printer"], built["gcode"])
    return Config(**built, printers=printers, source=source)


def _check_prusaslicer_templates(printer: PrinterSettings, gcode: GcodeSettings) -> None:
    """``template_language: prusaslicer``: every template expands on ``template_values``,
    and no temperature command of the expansion is above the printer's maximum."""
    if gcode.template_language != "prusaslicer":
        return
    try:
        expanded = check_templates({key: getattr(gcode, key) for key in TEMPLATE_KEYS},
                                   gcode.template_values)
    except PlaceholderError as exc:
        raise ConfigError(f"config: gcode.{exc}") from None
    for key, text in expanded.items():
        problem = template_temperature_problem(text, printer)
        if problem:
            raise ConfigError(f"config: gcode.{key} (expanded): {problem}")


def _check_temperatures(printer: PrinterSettings, gcode: GcodeSettings) -> None:
    """The ``gcode:`` temperatures and every temperature command its start and
    end templates hold are within the printer's maximum temperatures."""
    for key, heater in (("first_layer_nozzle_temp_c", "nozzle"), ("nozzle_temp_c", "nozzle"),
                        ("first_layer_bed_temp_c", "bed"), ("bed_temp_c", "bed")):
        problem = printer.over_limit(heater, getattr(gcode, key))
        if problem:
            raise ConfigError(f"config: gcode.{key} = {getattr(gcode, key):g}: {problem}")
    for key in ("start_gcode", "end_gcode") if gcode.template_language == "slicerd" else ():
        problem = template_temperature_problem(getattr(gcode, key), printer)
        if problem:
            raise ConfigError(f"config: gcode.{key}: {problem}")


def template_temperature_problem(template: str, printer: PrinterSettings) -> str | None:
    """``'line N: ...'`` for the first line of a G-code template that sets a
    heater above the printer's maximum (its ``{variables}`` are the checked
    settings, so only the numbers written in it count); None when none does."""
    for number, line in enumerate(template.splitlines(), 1):
        problem = temperature_problem(clean_command(re.sub(r"\{[^{}]*\}", "", line)), printer)
        if problem:
            return f"line {number}: {problem}"
    return None


def _tie_overhang_angle(built: dict, data: dict, overrides: list[tuple[str, str]]) -> None:
    """``support.angle_deg`` (what the supports stage holds up) and
    ``objective.overhang_angle_deg`` (what the optimizer avoids) are one angle.

    Giving one gives both; where both are given, a ``--set`` wins over the profile
    file; both given at the same level with different values is an error.
    """
    support, objective = built["support"], built["objective"]
    if support.angle_deg == objective.overhang_angle_deg:
        return
    in_file = {(section, key) for section, raw in data.items() if isinstance(raw, dict)
               for key in raw}
    objective_wins = False          # given by neither: the support section's angle holds
    for given in (set(overrides), in_file):
        gave_support = ("support", "angle_deg") in given
        gave_objective = ("objective", "overhang_angle_deg") in given
        if gave_support and gave_objective:
            raise ConfigError(
                f"config: support.angle_deg = {support.angle_deg:g} and "
                f"objective.overhang_angle_deg = {objective.overhang_angle_deg:g}: they are one "
                f"angle (what the supports hold up and what the optimizer avoids); give one, "
                f"or both equal")
        if gave_support or gave_objective:
            objective_wins = gave_objective
            break
    if objective_wins:
        built["support"] = dataclasses.replace(support, angle_deg=objective.overhang_angle_deg)
    else:
        built["objective"] = dataclasses.replace(objective, overhang_angle_deg=support.angle_deg)


# the profiles shipped in the repository's config/ folder
PROFILES_DIR = Path(__file__).resolve().parent.parent / "config"


def resolve_profile(name: str | Path) -> Path:
    """A profile file path; a bare name such as ``paper`` means ``config/paper.yaml``."""
    text = str(name)
    if "/" not in text and not text.endswith((".yaml", ".yml")):
        shipped = PROFILES_DIR / f"{text}.yaml"
        if shipped.exists():
            return shipped
    return Path(name)


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> Config:
    """Read a profile file (or the built-in default when ``path`` is None)."""
    if path is None:
        return build_config({}, overrides)
    path = resolve_profile(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config {path}: cannot read: {exc}") from None
    try:
        data = read_yaml(text, what="profile")
    except YamlUnreadable as exc:
        raise _yaml_error(path, exc) from None
    return build_config(data, overrides, source=str(path))


def _read_profile(path: Path, what: str) -> Any:
    """A profile file's parsed YAML (``what`` names it in errors)."""
    try:
        return read_yaml(path.read_text(encoding="utf-8"), what="profile")
    except FileNotFoundError:
        raise ConfigError(f"config {what} {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config {what} {path}: cannot read: {exc}") from None
    except YamlUnreadable as exc:
        raise _yaml_error(path, exc) from None


def printer_config(config: Config, entry: PrinterEntry, overrides: Iterable[str] = ()) -> Config:
    """The profile one printer slices with: ``entry.profile`` over ``config``,
    then the ``--set`` overrides again (they win), with the entry's port and baud
    in ``serial``. A printer profile holds stage sections only."""
    if not entry.profile:
        merged = config
    else:
        path = resolve_profile(entry.profile)
        data = _read_profile(path, f"printers.{entry.name}.profile")
        if isinstance(data, dict):
            for section in ("daemon", *_LISTS):
                if section in data:
                    raise ConfigError(f"config {path}: section {_q(section)} belongs in the main "
                                      f"profile, not in printer {entry.name!r}'s profile")
        merged = build_config(data, overrides, source=str(path), base=config)
    problem = template_temperature_problem(entry.eject_gcode, merged.printer)
    if problem:
        raise ConfigError(f"config: printers.{entry.name}.eject_gcode: {problem}")
    serial = dataclasses.replace(merged.serial, port=entry.port, baud=entry.baud)
    return dataclasses.replace(merged, serial=serial)


# the sections a folder profile or a sidecar may change: what slicing uses
SLICING_SECTIONS = ("printer", "mesh", "objective", "optimizer", "slicer", "toolpaths", "gcode")


def folder_profiles(entry: PrinterEntry) -> dict[str, Path]:
    """The ``inbox/<printer>/<profile>/`` folders a printer serves: every
    profile shipped in ``config/`` by its name, and the entry's own list (by
    the file's stem; they win on a clash)."""
    from daemon.settings import profile_folder_name

    found = {p.stem: p for p in sorted(PROFILES_DIR.glob("*.yaml"))}
    for item in entry.profiles:
        found[profile_folder_name(item)] = resolve_profile(item)
    return found


def folder_profile_config(config: Config, path: Path, overrides: Iterable[str] = ()) -> Config:
    """A folder profile over a printer's profile (``config``): its slicing
    sections only (a full profile such as ``config/default.yaml`` also holds
    ``daemon:`` and ``serial:``, which stay the daemon's), then the ``--set``
    overrides again (they win)."""
    data = _read_profile(path, "folder profile")
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"config {path}: expected a mapping of sections, got {_q(data)}")
    data = {k: v for k, v in (data or {}).items() if k in SLICING_SECTIONS or k not in
            (*_SECTIONS, *_LISTS)}
    merged = build_config(data, overrides, source=str(path), base=config)
    return dataclasses.replace(merged, serial=config.serial, daemon=config.daemon)


def _yaml_scalar(value: Any) -> str:
    if isinstance(value, tuple):
        return "[" + ", ".join(_yaml_scalar(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        text = repr(value)
        mantissa, e, exponent = text.partition("e")
        if e and "." not in mantissa:       # YAML 1.1 reads 1e-05 as a string
            text = f"{mantissa}.0e{exponent}"
        return text
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return repr(value)


def render_profile(config: Config, header: str = "") -> str:
    """The profile as commented YAML that :func:`load_config` reads back to ``config``."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    if lines:
        lines.append("")
    for name, cls in _SECTIONS.items():
        section = getattr(config, name)
        lines.append(f"{name}:")
        for f in fields(cls):
            doc = f.metadata.get("doc")
            comment = f"   # {doc}" if doc else ""
            lines.append(f"  {f.name}: {_yaml_scalar(getattr(section, f.name))}{comment}")
        lines.append("")
    return "\n".join(lines)

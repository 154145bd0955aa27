"""PrusaSlicer-family INI files: configs, config bundles, the installed vendor bundles.

A PrusaSlicer INI is read as PrusaSlicer reads it (boost's ``read_ini``): every line is
trimmed; a blank line or one starting with ``;`` or ``#`` is a comment; ``[name]`` opens a
section; anything else is ``key = value`` (both trimmed, the value kept as written: ``\\n`` for
a newline, ``%`` and ``;`` literal). A key given twice in a section, or a section given twice,
is an error. The keys before any section are an exported config's (File > Export > Export
Config); a bundle holds ``[printer:NAME]``, ``[filament:NAME]`` and ``[print:NAME]`` sections
(and a vendor bundle ``[vendor]`` and ``[printer_model:ID]``).

Inheritance is PrusaSlicer's (``flatten_configbundle_hierarchy`` in PresetBundle.cpp): a
preset's ``inherits`` names its parents (``;``-separated, in quotes where needed); its own keys
win, then its parents' from the last parent to the first (so the last parent wins over the
earlier ones), each parent already resolved the same way. A name in ``*stars*`` is abstract (a
template): it is inherited from, never listed or chosen. A preset is compatible with a printer
by its ``compatible_printers`` list, or else by its ``compatible_printers_condition`` (an
expression of the macro language, :mod:`gcode.placeholders`, on the printer's values); a
filament with a print likewise by ``compatible_prints`` / ``compatible_prints_condition``.

Every user mistake is a :class:`ProfileError`, one line naming the file, preset or key.
"""

from __future__ import annotations

import difflib
import os
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

from daemon.config import ConfigError
from gcode.placeholders import PlaceholderError, evaluate_boolean
from gcode.prusa_options import (Option, OptionValueError, canonical_key, default_option,
                                 join_strings, option_table, parse_value, split_strings)

GROUPS = ("printer", "filament", "print")
DEFAULT_BUNDLES_DIR = Path("/usr/share/PrusaSlicer/profiles")
BUNDLES_ENV = "SLICERD_PRUSA_BUNDLES"
# keys that only mean something inside a bundle: not written to a flat config
BUNDLE_ONLY_KEYS = ("inherits", "compatible_printers", "compatible_printers_condition",
                    "compatible_prints", "compatible_prints_condition", "renamed_from")


class ProfileError(ConfigError):
    """A PrusaSlicer file or preset that cannot be used: one line, shown as is."""


@dataclass
class IniFile:
    """An INI file as read: ``top`` the keys before any section, ``sections`` in order."""
    path: str
    top: dict[str, str] = field(default_factory=dict)
    sections: dict[str, dict[str, str]] = field(default_factory=dict)


def parse_ini(text: str, path: str) -> IniFile:
    """``text`` read as boost's ``read_ini`` reads it (:class:`ProfileError`: it cannot)."""
    ini = IniFile(path)
    current = ini.top
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in ";#":
            continue
        if line[0] == "[":
            if not line.endswith("]") or len(line) < 3:
                raise ProfileError(f"{path}: line {number}: a section header must be [name]")
            name = line[1:-1].strip()
            if name in ini.sections:
                raise ProfileError(f"{path}: line {number}: section [{name}] given twice")
            current = ini.sections[name] = {}
            continue
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ProfileError(f"{path}: line {number}: expected key = value or [section], "
                               f"got {line[:60]!r}; is this a PrusaSlicer INI?")
        if key in current:
            raise ProfileError(f"{path}: line {number}: key {key} given twice in its section")
        current[key] = value.strip()
    return ini


def read_ini(path: str | os.PathLike) -> IniFile:
    """A PrusaSlicer INI file (:class:`ProfileError`: missing, unreadable, not an INI, or
    holding no PrusaSlicer setting)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ProfileError(f"{path}: not a PrusaSlicer INI (not UTF-8 text)") from None
    if "\0" in text:
        raise ProfileError(f"{path}: not a PrusaSlicer INI (binary data)")
    ini = parse_ini(text, str(path))
    known = option_table()
    keys = set(ini.top) | {k for s in ini.sections.values() for k in s}
    if not any(key in known for key in keys):
        raise ProfileError(f"{path}: not a PrusaSlicer INI (no PrusaSlicer setting in it)")
    return ini


def _closest(name: str, names: list[str], what: str) -> str:
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.4)
    if not close:
        lowered = name.lower()
        close = [n for n in names if lowered in n.lower()][:3]
    return (f"; closest: {', '.join(repr(c) for c in close)}" if close
            else f"; {len(names)} {what}s, see slicerd profile list")


class Bundle:
    """A config bundle: presets by group, resolved on demand (abstract ones included)."""

    def __init__(self, ini: IniFile, name: str):
        self.ini, self.name, self.path = ini, name, ini.path
        self.raw: dict[str, dict[str, dict[str, str]]] = {g: {} for g in GROUPS}
        for section, keys in ini.sections.items():
            group, sep, preset = section.partition(":")
            if sep and group in GROUPS and preset:
                self.raw[group][preset] = keys
        self._resolved: dict[tuple[str, str], dict[str, str]] = {}
        self._typed: dict[tuple[str, str, str], dict[str, Option]] = {}

    @property
    def vendor(self) -> dict[str, str]:
        return self.ini.sections.get("vendor", {})

    def names(self, group: str) -> list[str]:
        """The presets a user may choose: every one but the abstract (``*name*``)."""
        return [n for n in self.raw[group] if not (n.startswith("*") and n.endswith("*"))]

    def parents(self, group: str, name: str) -> list[str]:
        text = self.raw[group][name].get("inherits", "")
        parents = split_strings(text)
        if parents is None:
            raise ProfileError(f"{self.path}: [{group}:{name}]: inherits = {text!r} is not a "
                               f"list of preset names")
        return [p for p in parents if p]

    def resolved(self, group: str, name: str, _chain: tuple[str, ...] = ()) -> dict[str, str]:
        """The preset's keys with its parents' filled in (PrusaSlicer's order); ``inherits``
        taken out."""
        key = (group, name)
        if key in self._resolved:
            return self._resolved[key]
        if name in _chain:
            raise ProfileError(f"{self.path}: [{group}:{name}] inherits itself "
                               f"({' -> '.join((*_chain, name))})")
        own = self.raw[group][name]
        merged = {k: v for k, v in own.items() if k != "inherits"}
        for parent in reversed(self.parents(group, name)):
            if parent not in self.raw[group]:
                raise ProfileError(f"{self.path}: [{group}:{name}] inherits an unknown preset "
                                   f"{parent!r}")
            for k, v in self.resolved(group, parent, (*_chain, name)).items():
                merged.setdefault(k, v)
        self._resolved[key] = merged
        return merged

    def typed(self, group: str, name: str) -> dict[str, Option]:
        """The resolved preset as typed options over PrusaSlicer's defaults (cached)."""
        key = ("typed", group, name)
        if key not in self._typed:
            self._typed[key] = typed_config(self.resolved(group, name))
        return self._typed[key]

    def find(self, group: str, name: str) -> str:
        """``name`` if the bundle has that choosable preset (:class:`ProfileError` naming the
        closest names if not)."""
        names = self.names(group)
        if name in names:
            return name
        raise ProfileError(f"{self.path}: no {group} preset {name!r}{_closest(name, names, group)}")

    def compatible(self, group: str, name: str, printer: str, print_name: str | None = None) -> bool:
        """Whether preset ``name`` of ``group`` (filament or print) fits the printer (and a
        filament the print, where one is given)."""
        keys = self.resolved(group, name)

        def fits(kind: str, other: str) -> bool:
            listed = split_strings(keys.get(f"compatible_{kind}s", "")) or []
            if listed:
                return other in listed
            return evaluate_condition(keys.get(f"compatible_{kind}s_condition", ""),
                                      self.typed(kind, other))
        return fits("printer", printer) and (
            group != "filament" or print_name is None or fits("print", print_name))


def evaluate_condition(text: str, config: dict[str, Option]) -> bool:
    """A ``compatible_*_condition``: empty is true; one PrusaSlicer cannot evaluate (a name
    the config lacks, not a boolean) is false, as PrusaSlicer takes it."""
    if not text.strip():
        return True
    try:
        return evaluate_boolean(text, config.get)
    except PlaceholderError:
        return False


# the keys PrusaSlicer's default presets hold beside its option defaults (PresetBundle's
# constructor): the preset names and the printer's identity, empty
_EMPTY_IDS = {"print_settings_id": Option("coString", ""),
              "filament_settings_id": Option("coStrings", ("",)),
              "printer_settings_id": Option("coString", ""),
              "printer_vendor": Option("coString", ""), "printer_model": Option("coString", ""),
              "printer_variant": Option("coString", "")}


@lru_cache(maxsize=1)
def _defaults() -> dict[str, Option]:
    config = {key: value for key in option_table()
              if (value := default_option(key)) is not None}
    config.update(_EMPTY_IDS)
    return config


def typed_config(keys: dict[str, str], *, defaults: bool = True) -> dict[str, Option]:
    """INI keys read into typed options, PrusaSlicer's defaults under them (a value of the
    wrong type: :class:`ProfileError`)."""
    config: dict[str, Option] = dict(_defaults()) if defaults else {}
    for key, text in keys.items():
        key = canonical_key(key)
        try:
            config[key] = parse_value(key, text)
        except OptionValueError as exc:
            raise ProfileError(f"{exc}") from None
    config.setdefault("num_extruders", Option("coInt", len(config["nozzle_diameter"].value)
                                              if "nozzle_diameter" in config else 1))
    return config


def bundles_dir(given: str | os.PathLike | None = None) -> Path:
    """The vendor bundles' folder: ``given``, else $SLICERD_PRUSA_BUNDLES, else PrusaSlicer's
    system folder."""
    path = Path(given or os.environ.get(BUNDLES_ENV) or DEFAULT_BUNDLES_DIR)
    if not path.is_dir():
        how = "--bundles" if given else (BUNDLES_ENV if os.environ.get(BUNDLES_ENV) else
                                         "the default (PrusaSlicer's profiles; --bundles DIR)")
        raise ProfileError(f"{path}: no such folder of PrusaSlicer vendor bundles ({how})")
    return path


def bundle_names(folder: Path) -> list[str]:
    return sorted(p.stem for p in folder.glob("*.ini"))


def load_bundle(folder: Path, name: str) -> Bundle:
    """The vendor bundle ``NAME.ini`` in ``folder`` (:class:`ProfileError` naming the closest
    bundles if there is none)."""
    path = folder / f"{name}.ini"
    if not path.is_file():
        names = bundle_names(folder)
        raise ProfileError(f"{folder}: no bundle {name!r}{_closest(name, names, 'bundle')}")
    return Bundle(read_ini(path), name)


@dataclass(frozen=True)
class Selection:
    """A printer, filament and print preset resolved into one PrusaSlicer config."""
    keys: dict[str, str]                 # INI text, every group merged (no defaults)
    names: dict[str, str]                # group -> preset name ('' where none)
    source: str

    @cached_property
    def config(self) -> dict[str, Option]:
        """The typed config PrusaSlicer slices with: its defaults, then the presets."""
        return typed_config(self.keys)


def select(bundle: Bundle, printer: str, filament: str | None, print_name: str | None) -> Selection:
    """The printer with a filament and a print preset of the bundle (None: the printer's
    ``default_filament_profile`` / ``default_print_profile``). A preset that does not fit
    the printer is a :class:`ProfileError`."""
    printer = bundle.find("printer", printer)
    pkeys = bundle.resolved("printer", printer)
    chosen = {"printer": printer}
    for group, given, default_key in (("print", print_name, "default_print_profile"),
                                      ("filament", filament, "default_filament_profile")):
        if given is None:
            given = default_preset(bundle, group, printer, chosen.get("print"))
        name = bundle.find(group, given)
        if not bundle.compatible(group, name, printer, chosen.get("print")):
            why = _incompatibility(bundle, group, name, printer)
            raise ProfileError(f"{bundle.path}: {group} {name!r} does not fit printer "
                               f"{printer!r}{why}")
        chosen[group] = name
    keys = merged_keys({g: bundle.resolved(g, chosen[g]) for g in GROUPS}, chosen)
    return Selection(keys, chosen, bundle.path)


def default_preset(bundle: Bundle, group: str, printer: str, print_name: str | None) -> str:
    """The preset PrusaSlicer selects for the printer: its ``default_print_profile`` /
    first fitting ``default_filament_profile``, else the first fitting one of the bundle
    (:class:`ProfileError`: none fits)."""
    pkeys = bundle.resolved("printer", printer)
    key = "default_print_profile" if group == "print" else "default_filament_profile"
    names = bundle.names(group)
    defaults = [d for d in split_strings(pkeys.get(key, "")) or [] if d in names]
    for name in (*defaults, *names):
        if bundle.compatible(group, name, printer, print_name):
            return name
    raise ProfileError(f"{bundle.path}: no {group} preset fits printer {printer!r}")


def _incompatibility(bundle: Bundle, group: str, name: str, printer: str) -> str:
    keys = bundle.resolved(group, name)
    condition = keys.get("compatible_printers_condition", "")
    if split_strings(keys.get("compatible_printers", "")):
        return " (not in its compatible_printers)"
    pconfig = typed_config(bundle.resolved("printer", printer))
    nozzle = pconfig["nozzle_diameter"].value[0] if "nozzle_diameter" in pconfig else None
    detail = f"; the printer's nozzle is {nozzle:g} mm" if "nozzle_diameter" in condition else ""
    return f" (its compatible_printers_condition: {condition.strip()}{detail})"


def merged_keys(groups: dict[str, dict[str, str]], names: dict[str, str]) -> dict[str, str]:
    """Print, filament and printer keys as one config (PrusaSlicer's full config: the ids
    set, the bundle-only keys out)."""
    keys: dict[str, str] = {}
    for group in GROUPS:
        for k, v in groups.get(group, {}).items():
            if k not in BUNDLE_ONLY_KEYS:
                keys[k] = v
    if names.get("print"):
        keys["print_settings_id"] = names["print"]
    if names.get("filament"):
        keys["filament_settings_id"] = join_strings([names["filament"]])
    if names.get("printer"):
        keys["printer_settings_id"] = names["printer"]
    return keys


def select_file(ini: IniFile, printer: str | None, filament: str | None,
                print_name: str | None) -> Selection:
    """An exported config (keys at the top) or a user's config bundle (sections)."""
    if ini.top and not any(":" in s for s in ini.sections):
        return Selection({k: v for k, v in ini.top.items() if k not in BUNDLE_ONLY_KEYS},
                         {"printer": ini.top.get("printer_settings_id", ""),
                          "filament": ini.top.get("filament_settings_id", ""),
                          "print": ini.top.get("print_settings_id", "")}, ini.path)
    bundle = Bundle(ini, Path(ini.path).stem)
    presets = ini.sections.get("presets", {})
    printer = printer or presets.get("printer") or _only(bundle, "printer")
    filament = filament or presets.get("filament") or _only(bundle, "filament", optional=True)
    print_name = print_name or presets.get("print") or _only(bundle, "print", optional=True)
    return select(bundle, printer, filament, print_name)


def _only(bundle: Bundle, group: str, optional: bool = False) -> str | None:
    names = bundle.names(group)
    if len(names) == 1:
        return names[0]
    if optional and not names:
        return None
    raise ProfileError(f"{bundle.path}: {len(names)} {group} presets; choose one with --{group}")


def flat_ini(selection: Selection) -> str:
    """The selection as one flat config (``prusa-slicer --load`` reads it): PrusaSlicer's
    keys only, sorted, as an exported config writes them."""
    lines = [f"# generated by slicerd from {selection.source}: "
             + ", ".join(f"{g} {n!r}" for g, n in selection.names.items() if n)]
    known = option_table()
    for key in sorted(selection.keys):
        if key in known:
            lines.append(f"{key} = {selection.keys[key]}")
    return "\n".join(lines) + "\n"

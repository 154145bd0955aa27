"""Per-job options in a sidecar: ``NAME.yaml`` beside ``NAME.stl``, taken with it.

Keys::

    copies: 3                     # print the part 3 times, one job after the other
    priority: 10                  # higher goes first in the queue (default 0)
    orientation: keep             # keep (as placed, +Z) | optimize (GSO) | X,Y,Z
    layer_height_mm: 0.2          # within printer.min/max_layer_height_mm
    hold: true                    # sliced, then waits for `slicerd ready` (an upload's print=false)
    printer: mk3s                 # this printer only (in a farm: any host's), as its inbox folder
    toolpaths.infill_percent: 40  # any --set key of a slicing section ...
    gcode:                        # ... or a section with its keys
      nozzle_temp_c: 215

:func:`parse_sidecar` reads and checks it once, when the file is claimed;
anything wrong is a :class:`SidecarError` with one line naming the sidecar
and the key. The options travel with the job as plain data (the job store's
``options_json``); :func:`job_config` applies them to the printer's profile
when the job is sliced (the ``--set`` keys are checked again there, against
that printer's profile).
"""

from __future__ import annotations

import errno
import math
import os
from typing import Any

from daemon.config import (SLICING_SECTIONS, Config, ConfigError, YamlUnreadable, build_config,
                           read_yaml)
from gcode.errors import quote, safe_text

MAX_SIDECAR_BYTES = 64 * 1024
# what a sidecar may hold once parsed (aliases expanded), and how deep: a few keys
MAX_SIDECAR_VALUES = 2_000
MAX_SIDECAR_DEPTH = 8
# the printer's own limits: set in its profile, never raised by a job
PRINTER_ONLY = ("printer.max_nozzle_temp_c", "printer.max_bed_temp_c")
SIDECAR_SUFFIXES = (".yaml", ".yml")
MAX_COPIES = 100
KEYS = ("copies", "priority", "orientation", "layer_height_mm", "hold", "printer")


class SidecarError(ValueError):
    """A bad sidecar: one line naming the file and the key."""


def _taken() -> str:
    return (", ".join(KEYS) + ", or SECTION.KEY of " + "/".join(SLICING_SECTIONS)
            + " (e.g. toolpaths.infill_percent)")


def parse_sidecar(text: str, name: str, base: Config) -> dict[str, Any]:
    """The sidecar's options as plain data: ``copies``, ``priority``,
    ``orientation`` ('optimize', 'keep' or [x, y, z]), ``layer_height_mm``
    (or None) and ``set`` ({section: {key: value}}), checked against ``base``."""
    try:
        data = read_yaml(text, max_nodes=MAX_SIDECAR_VALUES, max_depth=MAX_SIDECAR_DEPTH,
                         what="sidecar")
    except YamlUnreadable as exc:
        raise SidecarError(exc.message(name)) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SidecarError(f"{name}: expected a mapping of keys ({_taken()}), got {quote(data)}")
    options: dict[str, Any] = {"copies": 1, "priority": 0, "orientation": "optimize",
                               "layer_height_mm": None, "set": {}}
    for key, value in data.items():
        key = safe_text(str(key))
        if key == "copies":
            if isinstance(value, bool) or not isinstance(value, int) \
                    or not 1 <= value <= MAX_COPIES:
                raise SidecarError(f"{name}: copies = {quote(value)}: expected an integer from 1 to "
                                   f"{MAX_COPIES}")
            options["copies"] = value
        elif key == "priority":
            if isinstance(value, bool) or not isinstance(value, int) or abs(value) > 1000:
                raise SidecarError(f"{name}: priority = {quote(value)}: expected an integer from "
                                   f"-1000 to 1000 (higher goes first)")
            options["priority"] = value
        elif key == "hold":
            if not isinstance(value, bool):
                raise SidecarError(f"{name}: hold = {quote(value)}: expected true or false")
            if value:
                options["hold"] = True
        elif key == "printer":
            if not isinstance(value, str) or not value.strip() or len(value) > 200:
                raise SidecarError(f"{name}: printer = {quote(value)}: expected a printer's name")
            options["printer"] = value.strip()
        elif key == "orientation":
            options["orientation"] = _orientation(value, name)
        elif key == "layer_height_mm":
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise SidecarError(f"{name}: layer_height_mm = {quote(value)}: expected a number "
                                   f"of mm > 0")
            options["layer_height_mm"] = float(value)
        elif "." in key:
            section, _, sub = key.partition(".")
            _add_setting(options["set"], section, sub, value, name, key)
        elif key in SLICING_SECTIONS and isinstance(value, dict):
            for sub, item in value.items():
                _add_setting(options["set"], key, str(sub), item, name, f"{key}.{sub}")
        else:
            raise SidecarError(f"{name}: unknown key {quote(key)}; a sidecar takes {_taken()}")
    job_config(base, options, name)        # the --set keys and the layer height, checked once
    return options


def _add_setting(target: dict, section: str, key: str, value: Any, name: str, shown: str):
    if section not in SLICING_SECTIONS:
        raise SidecarError(f"{name}: {shown}: section {quote(section)} cannot be set per job; a "
                           f"sidecar takes {_taken()}")
    if not key or "." in key:
        raise SidecarError(f"{name}: {shown}: expected SECTION.KEY, e.g. toolpaths.infill_percent")
    if f"{section}.{key}" in PRINTER_ONLY:
        raise SidecarError(f"{name}: {shown}: the printer's own limit; set it in the printer's "
                           f"profile, not per job")
    target.setdefault(section, {})[key] = value


def _orientation(value: Any, name: str) -> Any:
    if value in ("keep", "optimize"):
        return value
    parts = value if isinstance(value, list) else str(value).split(",")
    try:
        vector = [float(p) for p in parts]
    except (TypeError, ValueError, OverflowError):
        vector = []
    if len(vector) != 3 or not all(math.isfinite(v) for v in vector):
        raise SidecarError(f"{name}: orientation = {quote(value)}: expected keep, optimize or a "
                           f"direction X,Y,Z (e.g. 0,0,1)")
    largest = max(abs(v) for v in vector)
    if largest == 0:
        raise SidecarError(f"{name}: orientation = {quote(value)}: the zero vector is not a "
                           f"direction")
    scaled = [v / largest for v in vector]      # no overflow (1e200) or underflow (1e-320)
    norm = math.hypot(*scaled)
    return [v / norm for v in scaled]


def job_config(base: Config, options: dict[str, Any], name: str) -> Config:
    """``base`` (the printer's or folder's profile) with the sidecar's
    ``set`` keys applied; :class:`SidecarError` naming the key when one is
    unknown or out of range, or the layer height is outside the printer's."""
    config = base
    if options.get("set"):
        try:
            config = build_config(options["set"], (), source=name, base=base)
        except ConfigError as exc:
            text = str(exc)
            for prefix in ("config: ", f"config {name}: "):
                if text.startswith(prefix):
                    text = text[len(prefix):]
            raise SidecarError(f"{name}: {text}") from None
    h = options.get("layer_height_mm")
    printer = config.printer
    if h is not None and not printer.min_layer_height_mm <= h <= printer.max_layer_height_mm:
        raise SidecarError(f"{name}: layer_height_mm = {h:g}: outside the printer's "
                           f"[{printer.min_layer_height_mm:g}, {printer.max_layer_height_mm:g}] "
                           f"mm (printer.min_layer_height_mm, printer.max_layer_height_mm)")
    return config


def read_sidecar(path, name: str, base: Config) -> dict[str, Any]:
    """:func:`parse_sidecar` of a file (size-capped, UTF-8)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise SidecarError(f"{name}: symbolic link refused; drop the file itself (nothing "
                               f"outside the inbox is read)") from None
        raise SidecarError(f"{name}: cannot read: {exc.strerror or exc}") from None
    with os.fdopen(fd, "rb") as fh:
        data = fh.read(MAX_SIDECAR_BYTES + 1)
    if len(data) > MAX_SIDECAR_BYTES:
        raise SidecarError(f"{name}: larger than {MAX_SIDECAR_BYTES // 1024} KB; a sidecar holds "
                           f"a few keys")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise SidecarError(f"{name}: not UTF-8 text") from None
    return parse_sidecar(text, name, base)

"""A PrusaSlicer config (printer + filament + print) as a slicerd profile.

:func:`map_config` turns the typed PrusaSlicer options (:mod:`daemon.prusa_profiles`) into
slicerd's sections and keys, each value with the INI keys it came from; every PrusaSlicer
key that sets nothing is listed as unmapped, and what does not translate exactly (a custom
bed shape, a bed origin off 0,0) is a warning. :func:`render_import` writes the profile as
YAML that ``--config`` reads (it is validated through :func:`daemon.config.build_config`
before it is written). The start, end and layer G-code stay in PrusaSlicer's macro language
(``gcode.template_language: prusaslicer``), with the values they refer to.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gcode.placeholders import TEMPLATE_KEYS, variables
from gcode.prusa_options import Option, canonical_key
from daemon.link.dialects import DIALECTS
from daemon.config import ConfigError, _yaml_scalar, build_config
from daemon.prusa_profiles import ProfileError, Selection

# gcode_flavor -> the printer link's dialect (daemon/link/dialects.py) where one fits;
# the link recognises the firmware from M115 at connect, this is what the profile expects
FLAVOR_DIALECTS = {"marlin": "marlin1", "marlinlegacy": "marlin1", "marlin2": "marlin2",
                   "klipper": "klipper", "reprapfirmware": "reprapfirmware",
                   "repetier": "repetier", "smoothie": "smoothie"}


# keys that describe the presets or PrusaSlicer's own behaviour, not the print: never
# reported as unmapped
IGNORED = {"print_settings_id", "filament_settings_id", "printer_settings_id", "printer_model",
           "printer_variant", "printer_vendor", "printer_technology", "printer_notes",
           "print_notes", "filament_notes", "notes", "default_print_profile",
           "default_filament_profile", "host_type", "thumbnails", "post_process",
           "output_filename_format", "gcode_comments", "gcode_label_objects", "bed_custom_texture",
           "bed_custom_model", "filament_vendor", "filament_cost", "filament_colour",
           "extruder_colour", "color_change_gcode", "pause_print_gcode", "template_custom_gcode",
           "compatible_printers_condition_cummulative", "compatible_prints_condition_cummulative",
           "inherits_cummulative", "filament_type", "filament_soluble", "wipe_tower",
           "single_extruder_multi_material", "complete_objects", "toolchange_gcode",
           "start_filament_gcode", "end_filament_gcode", "between_objects_gcode", "autoemit_temperature_commands"}


@dataclass
class Mapped:
    """The profile's values: ``values[section][key] = (value, 'ini_key = text; ...')``."""
    values: dict[str, dict[str, tuple[Any, str]]] = field(default_factory=dict)
    used: set[str] = field(default_factory=set)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def set(self, section: str, key: str, value: Any, *sources: str, config=None) -> None:
        texts = []
        for name in sources:
            self.used.add(name)
            if config is not None and name in config:
                text = config[name].text()
                texts.append(f"{name} = {text if len(text) < 60 else text[:57] + '...'}")
            else:
                texts.append(name)
        self.values.setdefault(section, {})[key] = (value, "; ".join(texts))


def _first(config: dict[str, Option], key: str, default: Any = None) -> Any:
    opt = config.get(key)
    if opt is None:
        return default
    if opt.is_vector:
        return opt.value[0] if opt.value and opt.value[0] is not None else default
    return opt.value


def _float_or_percent(config: dict[str, Option], key: str, of: float) -> float:
    """A float-or-percent option in mm (or mm/s): a percentage of ``of``."""
    value = _first(config, key, (0.0, False))
    if isinstance(value, tuple):
        number, percent = value
        return number / 100 * of if percent else number
    return float(value)


def map_config(config: dict[str, Option]) -> Mapped:
    m = Mapped()
    c = config
    first = lambda key, default=None: _first(c, key, default)  # noqa: E731

    # -- printer ------------------------------------------------------------------------
    name = first("printer_settings_id") or first("printer_model") or "PrusaSlicer printer"
    m.set("printer", "name", name, "printer_settings_id", config=c)
    points = c["bed_shape"].value
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    width, depth = max(xs) - min(xs), max(ys) - min(ys)
    if len(points) != 4 or len({round(x, 6) for x in xs}) != 2 or len({round(y, 6) for y in ys}) != 2:
        m.warnings.append(f"bed_shape is not a rectangle ({len(points)} points): its "
                          f"bounding rectangle {width:g} x {depth:g} mm is used")
    m.set("printer", "bed_x_mm", width, "bed_shape", config=c)
    m.set("printer", "bed_y_mm", depth, "bed_shape", config=c)
    if (min(xs), min(ys)) != (0.0, 0.0):        # the printable area starts off the origin
        m.set("printer", "bed_origin_x_mm", float(min(xs)), "bed_shape", config=c)
        m.set("printer", "bed_origin_y_mm", float(min(ys)), "bed_shape", config=c)
    m.set("printer", "max_z_mm", first("max_print_height"), "max_print_height", config=c)
    nozzle = first("nozzle_diameter")
    m.set("printer", "nozzle_diameter_mm", nozzle, "nozzle_diameter", config=c)
    m.set("printer", "filament_diameter_mm", first("filament_diameter"), "filament_diameter",
          config=c)
    m.set("printer", "extrusion_multiplier", float(first("extrusion_multiplier", 1.0)),
          "extrusion_multiplier", config=c)
    if first("filament_density", 0) > 0:
        m.set("printer", "filament_density_g_cm3", first("filament_density"), "filament_density",
              config=c)
    # the print preset's layer height is the layer height, as in PrusaSlicer: the optimizer's
    # bounds are both at it (widen them towards min/max_layer_height to let it choose)
    layer_h = first("layer_height")
    m.set("printer", "min_layer_height_mm", layer_h, "layer_height", "min_layer_height", config=c)
    m.set("printer", "max_layer_height_mm", layer_h, "layer_height", "max_layer_height", config=c)
    m.set("printer", "first_layer_height_mm", _float_or_percent(c, "first_layer_height", layer_h),
          "first_layer_height", config=c)
    m.set("printer", "z_step_mm", 0.0, "layer_height", config=c)
    temps = [first(k, 0) for k in ("temperature", "first_layer_temperature")]
    beds = [first(k, 0) for k in ("bed_temperature", "first_layer_bed_temperature")]
    m.set("printer", "max_nozzle_temp_c", float(max(275, *temps)), "temperature",
          "first_layer_temperature", config=c)
    m.set("printer", "max_bed_temp_c", float(max(120, *beds)), "bed_temperature",
          "first_layer_bed_temperature", config=c)

    # -- gcode --------------------------------------------------------------------------
    for key, ini in (("nozzle_temp_c", "temperature"),
                     ("first_layer_nozzle_temp_c", "first_layer_temperature"),
                     ("bed_temp_c", "bed_temperature"),
                     ("first_layer_bed_temp_c", "first_layer_bed_temperature")):
        m.set("gcode", key, float(first(ini, 0)), ini, config=c)
    m.set("gcode", "relative_e", bool(first("use_relative_e_distances")),
          "use_relative_e_distances", config=c)
    # cooling (PrusaSlicer's CoolingBuffer): with cooling off no layer is slowed and the fan
    # follows no layer time (fan_always_on alone runs it at min_fan_speed)
    cooling = bool(first("cooling", True))
    m.set("gcode", "min_layer_time_s",
          float(first("slowdown_below_layer_time", 0)) if cooling else 0.0,
          "slowdown_below_layer_time", "cooling", config=c)
    m.set("gcode", "min_print_speed_mm_s", float(first("min_print_speed", 10)) or 10.0,
          "min_print_speed", config=c)
    m.set("gcode", "fan_below_layer_time_s",
          float(first("fan_below_layer_time", 0)) if cooling else 0.0,
          "fan_below_layer_time", "cooling", config=c)
    m.set("gcode", "min_fan_percent", float(first("min_fan_speed", 0)), "min_fan_speed", config=c)
    m.set("gcode", "max_fan_percent", float(first("max_fan_speed", 100)), "max_fan_speed",
          config=c)
    m.set("gcode", "fan_always_on", bool(first("fan_always_on", False)), "fan_always_on",
          config=c)
    m.set("gcode", "fan_start_layer", int(first("disable_fan_first_layers", 1)),
          "disable_fan_first_layers", config=c)
    m.set("gcode", "fan_pwm_exact", True, "PrusaSlicer's M106 S")
    m.used.discard("PrusaSlicer's M106 S")
    m.set("gcode", "full_fan_layer", int(first("full_fan_speed_layer", 0)),
          "full_fan_speed_layer", config=c)
    m.set("gcode", "bridge_fan_percent", float(first("bridge_fan_speed", 100)),
          "bridge_fan_speed", config=c)
    m.set("gcode", "template_language", "prusaslicer", "PrusaSlicer's macro language")
    m.used.discard("PrusaSlicer's macro language")
    names: set[str] = set()
    for key in TEMPLATE_KEYS:
        text = first(key, "")
        m.set("gcode", key, text, key)
        names |= variables(text)
    values = tuple(f"{n} = {c[n].text()}" for n in sorted(names) if n in c)
    m.set("gcode", "template_values", values, *sorted(n for n in names if n in c))
    usage = first("machine_limits_usage", "time_estimate_only")
    m.set("gcode", "write_machine_limits", usage == "emit_to_gcode", "machine_limits_usage",
          config=c)
    extruding = first("machine_max_acceleration_extruding", 0) or 1000.0
    # the printing moves' M204: the machine's limit, and PrusaSlicer's per-feature
    # accelerations where default_acceleration turns them on (GCode.cpp: first layer,
    # perimeter, bridge, infill, else the default; each capped at the limit, as its estimate
    # caps them)
    m.set("gcode", "max_acceleration_mm_s2", float(extruding),
          "machine_max_acceleration_extruding", config=c)
    if first("default_acceleration", 0) > 0:
        for key in ("default_acceleration", "first_layer_acceleration", "perimeter_acceleration",
                    "bridge_acceleration", "infill_acceleration"):
            m.set("gcode", f"{key}_mm_s2", float(first(key, 0)), key, config=c)
        # GCodeWriter: M204 P for Marlin 2 and RepRapFirmware, M204 S for the others
        m.set("gcode", "acceleration_word",
              "P" if first("gcode_flavor", "") in ("marlin2", "reprapfirmware") else "S",
              "gcode_flavor", config=c)
    else:
        m.used.update(("default_acceleration", "first_layer_acceleration",
                       "perimeter_acceleration", "bridge_acceleration", "infill_acceleration"))
    m.set("gcode", "travel_acceleration_mm_s2",
          float(first("machine_max_acceleration_travel", 0) or extruding),
          "machine_max_acceleration_travel", config=c)
    m.set("gcode", "retract_acceleration_mm_s2",
          float(first("machine_max_acceleration_retracting", 0) or extruding),
          "machine_max_acceleration_retracting", config=c)
    m.set("gcode", "max_feedrate_xy_mm_s",
          float(min(first("machine_max_feedrate_x"), first("machine_max_feedrate_y"))),
          "machine_max_feedrate_x", "machine_max_feedrate_y", config=c)
    m.set("gcode", "max_feedrate_z_mm_s", float(first("machine_max_feedrate_z")),
          "machine_max_feedrate_z", config=c)
    m.set("gcode", "max_feedrate_e_mm_s", float(first("machine_max_feedrate_e")),
          "machine_max_feedrate_e", config=c)
    flavor = first("gcode_flavor", "")
    dialect = FLAVOR_DIALECTS.get(flavor)
    if dialect is not None and "PRINTER_VENDOR_PRUSA3D" in first("printer_notes", ""):
        dialect = "prusa"           # Prusa's Marlin fork, its own dialect
    assert dialect is None or dialect in DIALECTS, dialect
    m.used.add("gcode_flavor")
    if dialect is not None:
        m.notes.append(f"gcode_flavor = {flavor}: the printer link's {dialect} dialect (it "
                       f"recognises the firmware from M115 when it connects)")
    else:
        m.warnings.append(f"gcode_flavor = {flavor}: no firmware dialect of the printer link "
                          f"matches; slicerd writes Marlin G-code")

    # -- toolpaths ----------------------------------------------------------------------
    m.set("toolpaths", "perimeters", int(first("perimeters")), "perimeters", config=c)
    width = _float_or_percent(c, "extrusion_width", layer_h) or 1.125 * nozzle
    m.set("toolpaths", "extrusion_width_factor", round(width / nozzle, 4), "extrusion_width",
          config=c)
    first_width = _float_or_percent(c, "first_layer_extrusion_width", layer_h) or width
    m.set("toolpaths", "first_layer_width_factor", round(first_width / nozzle, 4),
          "first_layer_extrusion_width", config=c)
    m.set("toolpaths", "wall_order",
          "outer_first" if first("external_perimeters_first") else "inner_first",
          "external_perimeters_first", config=c)
    m.set("toolpaths", "thin_walls", bool(first("thin_walls")), "thin_walls", config=c)
    m.set("toolpaths", "infill_percent", float(first("fill_density")), "fill_density", config=c)
    pattern = first("fill_pattern")
    if pattern in ("rectilinear", "grid", "gyroid"):
        m.set("toolpaths", "infill_pattern", pattern, "fill_pattern", config=c)
    else:
        m.warnings.append(f"fill_pattern = {pattern}: slicerd has rectilinear, grid and gyroid; "
                          f"grid is used")
        m.set("toolpaths", "infill_pattern", "grid", "fill_pattern", config=c)
    skins = {first("top_fill_pattern"), first("bottom_fill_pattern")}
    skin = "monotonic" if "monotonic" in skins else "rectilinear"
    if not skins <= {"monotonic", "rectilinear"}:
        m.warnings.append(f"top/bottom_fill_pattern = {', '.join(sorted(skins))}: slicerd has "
                          f"rectilinear and monotonic skins; {skin} is used")
    elif len(skins) > 1:
        m.warnings.append("top_fill_pattern and bottom_fill_pattern differ: slicerd has one "
                          "skin pattern; monotonic is used")
    m.set("toolpaths", "skin_pattern", skin, "top_fill_pattern", "bottom_fill_pattern", config=c)
    m.set("toolpaths", "seam_position", first("seam_position"), "seam_position", config=c)
    m.set("toolpaths", "infill_angle_deg", float(first("fill_angle")), "fill_angle", config=c)
    top, bottom = int(first("top_solid_layers")), int(first("bottom_solid_layers"))
    m.set("toolpaths", "top_layers", top, "top_solid_layers", config=c)
    m.set("toolpaths", "bottom_layers", bottom, "bottom_solid_layers", config=c)
    m.set("toolpaths", "min_skin_thickness_mm",
          float(max(first("top_solid_min_thickness", 0), first("bottom_solid_min_thickness", 0))),
          "top_solid_min_thickness", "bottom_solid_min_thickness", config=c)
    perimeter = float(first("perimeter_speed"))
    m.set("toolpaths", "wall_speed_mm_s", perimeter, "perimeter_speed", config=c)
    m.set("toolpaths", "outer_wall_speed_mm_s",
          _float_or_percent(c, "external_perimeter_speed", perimeter), "external_perimeter_speed",
          config=c)
    infill_speed = float(first("infill_speed"))
    m.set("toolpaths", "print_speed_mm_s", infill_speed, "infill_speed", config=c)
    m.set("toolpaths", "skin_speed_mm_s", _float_or_percent(c, "solid_infill_speed", infill_speed),
          "solid_infill_speed", config=c)
    m.set("toolpaths", "travel_speed_mm_s", float(first("travel_speed")), "travel_speed", config=c)
    m.set("toolpaths", "first_layer_speed_mm_s",
          _float_or_percent(c, "first_layer_speed", perimeter), "first_layer_speed", config=c)
    m.set("toolpaths", "retract_length_mm", float(first("retract_length", 0)), "retract_length",
          config=c)
    m.set("toolpaths", "retract_speed_mm_s", float(first("retract_speed", 40)), "retract_speed",
          config=c)
    m.set("toolpaths", "retract_min_travel_mm", float(first("retract_before_travel", 2)),
          "retract_before_travel", config=c)
    m.set("toolpaths", "combing", bool(first("only_retract_when_crossing_perimeters")),
          "only_retract_when_crossing_perimeters", config=c)
    m.set("toolpaths", "retract_layer_change", bool(first("retract_layer_change", False)),
          "retract_layer_change", config=c)
    m.set("toolpaths", "z_hop_mm", float(first("retract_lift", 0)), "retract_lift", config=c)
    brim, skirts = float(first("brim_width", 0)), int(first("skirts", 0))
    adhesion = "brim" if brim > 0 else "skirt" if skirts > 0 else "none"
    m.set("toolpaths", "adhesion", adhesion, "brim_width", "skirts", config=c)
    if skirts > 0:
        m.set("toolpaths", "skirt_loops", skirts, "skirts", config=c)
        m.set("toolpaths", "skirt_distance_mm", float(first("skirt_distance")), "skirt_distance",
              config=c)
    if brim > 0:
        m.set("toolpaths", "brim_width_mm", brim, "brim_width", config=c)
    overlap = _float_or_percent(c, "infill_overlap", width)
    m.set("toolpaths", "infill_overlap_percent", round(100 * overlap / width, 3), "infill_overlap",
          config=c)
    if first("solid_infill_below_area", 0) > 0:
        m.set("toolpaths", "solid_infill_below_area_mm2", float(first("solid_infill_below_area")),
              "solid_infill_below_area", config=c)
    m.used.add("solid_infill_below_area")
    m.used.add("resolution")            # 0: PrusaSlicer's own resolution, slicerd's default
    if first("resolution", 0) > 0:
        m.set("toolpaths", "resolution_mm", float(first("resolution")), "resolution", config=c)

    # -- support ------------------------------------------------------------------------
    m.set("support", "enabled", "on" if first("support_material") else "off", "support_material",
          config=c)
    threshold = float(first("support_material_threshold", 0))
    if threshold > 0:
        m.set("support", "angle_deg", 90.0 - threshold, "support_material_threshold", config=c)
    m.set("support", "buildplate_only", bool(first("support_material_buildplate_only")),
          "support_material_buildplate_only", config=c)
    contact = float(first("support_material_contact_distance", 0.2))
    if contact > 0:
        m.set("support", "z_distance_mm", contact, "support_material_contact_distance", config=c)
    m.set("support", "xy_distance_mm",
          _float_or_percent(c, "support_material_xy_spacing", width), "support_material_xy_spacing",
          config=c)
    m.set("support", "spacing_mm", float(first("support_material_spacing")) + width,
          "support_material_spacing", config=c)
    m.set("support", "interface_layers", int(first("support_material_interface_layers")),
          "support_material_interface_layers", config=c)
    m.set("support", "interface_spacing_mm",
          float(first("support_material_interface_spacing")) + width,
          "support_material_interface_spacing", config=c)
    support_speed = float(first("support_material_speed"))
    m.set("support", "speed_mm_s", support_speed, "support_material_speed", config=c)
    m.set("support", "interface_speed_mm_s",
          _float_or_percent(c, "support_material_interface_speed", support_speed),
          "support_material_interface_speed", config=c)
    m.set("support", "bridge_speed_mm_s", float(first("bridge_speed")), "bridge_speed", config=c)
    m.set("support", "bridge_flow_percent", 100.0 * float(first("bridge_flow_ratio", 1)),
          "bridge_flow_ratio", config=c)
    return m


def unmapped_keys(keys: dict[str, str], mapped: Mapped) -> list[str]:
    """The selection's PrusaSlicer keys that set nothing in the profile."""
    return sorted(k for k in keys
                  if canonical_key(k) not in mapped.used and canonical_key(k) not in IGNORED)


def build_mapped(mapped: Mapped, source: str):
    """The mapped values validated as a slicerd :class:`~daemon.config.Config`
    (:class:`ProfileError` naming the key if a value is out of slicerd's range)."""
    data = {section: {k: v for k, (v, _) in keys.items()} for section, keys in mapped.values.items()}
    try:
        return build_config(data, source=source)
    except ConfigError as exc:
        raise ProfileError(f"{source}: the imported profile does not fit slicerd: "
                           f"{str(exc).removeprefix('config: ')}") from None


def render_import(selection: Selection) -> tuple[str, Mapped, list[str]]:
    """The selection as a commented slicerd profile YAML, the mapping, the unmapped keys."""
    mapped = map_config(selection.config)
    build_mapped(mapped, selection.source)
    unmapped = unmapped_keys(selection.keys, mapped)
    chosen = ", ".join(f"{g} {n!r}" for g, n in selection.names.items() if n)
    lines = [f"# slicerd profile imported from {selection.source}",
             f"# {chosen}" if chosen else "#",
             "# every value: the PrusaSlicer key(s) it came from", ""]
    for warning in mapped.warnings:
        lines.append(f"# warning: {warning}")
    for note in mapped.notes:
        lines.append(f"# {note}")
    if mapped.warnings or mapped.notes:
        lines.append("")
    for section, keys in mapped.values.items():
        lines.append(f"{section}:")
        for key, (value, source) in keys.items():
            lines.append(f"  {key}: {_yaml_scalar(value)}   # {source}")
        lines.append("")
    lines.append(f"# PrusaSlicer keys not mapped ({len(unmapped)}): nothing in slicerd takes them")
    for key in unmapped:
        text = selection.keys[key]
        lines.append(f"#   {key} = {text if len(text) < 70 else text[:67] + '...'}")
    return "\n".join(lines) + "\n", mapped, unmapped

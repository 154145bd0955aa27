"""Typed, frozen settings for every gcode stage.

Each section of a profile YAML maps onto one dataclass below. Bounds and
choices are declared next to the field with :func:`setting`; the loader in
``daemon.config`` reads them, so a new option is one line here and nowhere
else. Nothing in ``gcode`` ever sees a raw dict: stages receive these objects.

Units are in the names (``_mm``, ``_mm_s``, ``_deg``, ``_s``, ``_c``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

from gcode.tolerances import LAYER_HEIGHT_FIT_MM, Z_STEP_REL


def setting(default: Any, *, min: float | None = None, max: float | None = None,
            above: float | None = None, choices: tuple | None = None,
            doc: str = "") -> Any:
    """A dataclass field with the bounds the config loader enforces.

    ``min``/``max`` are inclusive, ``above`` is an exclusive lower bound,
    ``choices`` restricts strings to a set.
    """
    meta = {"min": min, "max": max, "above": above, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        raise TypeError("mutable defaults are not allowed; use a tuple")
    return field(default=default, metadata=meta)


class SettingsError(ValueError):
    """A cross-field check failed; the message names the keys."""


@dataclass(frozen=True)
class PrinterSettings:
    name: str = setting("Generic Marlin 220x220x250", doc="shown in G-code headers")
    bed_x_mm: float = setting(220.0, above=0, max=2000, doc="printable bed width (X)")
    bed_y_mm: float = setting(220.0, above=0, max=2000, doc="printable bed depth (Y)")
    bed_origin_x_mm: float = setting(
        0.0, min=-2000, max=2000,
        doc="the machine's X at the printable bed's corner: every X the G-code holds is the "
            "bed's plus this (PrusaSlicer's bed_shape starting off 0,0)")
    bed_origin_y_mm: float = setting(0.0, min=-2000, max=2000,
                                     doc="the same for Y")
    max_z_mm: float = setting(250.0, above=0, max=2000, doc="printable height (Z)")
    nozzle_diameter_mm: float = setting(0.4, min=0.05, max=3.0,
                                        doc="the nozzle's bore; extrusion widths are factors of it")
    filament_diameter_mm: float = setting(1.75, min=0.5, max=5.0,
                                          doc="the filament's diameter; E is in mm of it")
    filament_density_g_cm3: float = setting(1.24, above=0, max=20, doc="PLA 1.24")
    extrusion_multiplier: float = setting(
        1.0, above=0, max=2.0,
        doc="every extrusion's E is multiplied by this (the filament's flow calibration; "
            "PrusaSlicer's extrusion_multiplier)")
    min_layer_height_mm: float = setting(0.08, above=0, max=5.0,
                                         doc="thinnest layer (the optimizer's lower bound on h)")
    max_layer_height_mm: float = setting(0.32, above=0, max=5.0,
                                         doc="thickest layer (the optimizer's upper bound on h)")
    first_layer_height_mm: float = setting(0.2, above=0, max=5.0,
                                           doc="the first layer's thickness, whatever h the optimizer chooses")
    z_step_mm: float = setting(0.04, min=0, max=1.0,
                               doc="layer heights are snapped to multiples of it; 0 disables")
    max_nozzle_temp_c: float = setting(
        275.0, min=0, max=500,
        doc="the hottest nozzle target the printer takes: the gcode: temperatures and every "
            "temperature command of a dropped or uploaded G-code file are held to it")
    max_bed_temp_c: float = setting(
        120.0, min=0, max=200, doc="the hottest bed target, held to like max_nozzle_temp_c")

    def over_limit(self, heater: str, temp_c: float) -> str | None:
        """What is wrong with a target of ``temp_c`` for ``heater`` ('nozzle'
        or 'bed'), naming the limit's key; None when within it."""
        key = f"max_{heater}_temp_c"
        limit = getattr(self, key)
        if temp_c <= limit:
            return None
        return (f"{heater} target {temp_c:g} °C is above the printer's maximum of {limit:g} °C "
                f"(printer.{key})")

    def check(self) -> None:
        if self.min_layer_height_mm > self.max_layer_height_mm:
            raise SettingsError(
                f"printer.min_layer_height_mm = {self.min_layer_height_mm} is above "
                f"printer.max_layer_height_mm = {self.max_layer_height_mm}")
        if self.z_step_mm > 0:
            lo = math.ceil(self.min_layer_height_mm / self.z_step_mm - Z_STEP_REL) * self.z_step_mm
            if lo > self.max_layer_height_mm + LAYER_HEIGHT_FIT_MM:
                raise SettingsError(
                    f"printer.z_step_mm = {self.z_step_mm}: no multiple of it lies in "
                    f"[{self.min_layer_height_mm}, {self.max_layer_height_mm}] mm")


@dataclass(frozen=True)
class MeshSettings:
    max_facets: int = setting(5_000_000, min=1, doc="models with more facets are refused")
    max_file_size_mb: float = setting(512.0, above=0, doc="larger model files are refused")
    merge_tolerance_mm: float = setting(1e-5, min=0, max=0.01,
                                        doc="vertices closer than this are one vertex")


@dataclass(frozen=True)
class ObjectiveSettings:
    """What the optimizer minimises (the ``objective:`` section).

    ``form: paper`` is the paper's eq. 1, Y = k1 dV + k2 T (``config/paper.yaml``).
    ``form: printable`` (the default) is in seconds of print time:
    Y = time + quality_s_mm3 * (dV + ridge) + support_s_mm3 * support
    - bed_contact_s_mm2 * min(contact, bed_contact_target_mm2), with
    time = (surface_time_s_mm * area + volume_time_s_mm2 * volume
    + layer_time_s * height + support_time_s_mm2 * support) / h
    (see ``docs/orientation.md``).
    """

    form: str = setting("printable", choices=("paper", "printable"),
                        doc="paper: Y = k1 dV + k2 T (eq. 1); printable: Y in seconds of print "
                            "time with quality, support and bed contact")
    k1: float = setting(0.6, min=0, doc="paper form: weight of the volume error (mm^3)")
    k2: float = setting(0.4, min=0, doc="paper form: weight of the layer count")
    flat_tolerance_deg: float = setting(
        0.5, min=0, max=10, doc="facets this close to a layer plane make no step (eq. 9)")
    quality_s_mm3: float = setting(
        15.0, min=0, max=1e6,
        doc="printable: print seconds worth 1 mm^3 less surface error (staircase dV and the "
            "extrusions' rounded edges); higher = thinner layers")
    overhang_angle_deg: float = setting(
        50.0, min=0, max=90,
        doc="printable: facets overhanging more than this from vertical need support")
    support_s_mm3: float = setting(
        0.3, min=0, max=1e6,
        doc="printable: seconds charged per mm^3 of estimated support region beyond its print "
            "time (material, removal, scars)")
    bed_contact_s_mm2: float = setting(
        20.0, min=0, max=1e6, doc="printable: seconds credited per mm^2 of flat face on the bed, "
                                 "up to bed_contact_target_mm2")
    bed_contact_target_mm2: float = setting(
        100.0, min=0, doc="printable: bed contact beyond this earns nothing more; less is warned")
    keep_as_given_s: float = setting(
        10.0, min=0, max=1e6,
        doc="printable: the model as given (+Z up) is kept where its Y is within this many "
            "seconds of the optimum's (a tie: the XYZ cube prints as drawn); 0 = always the "
            "optimum")
    layer_time_s: float = setting(
        1.55, min=0, doc="printable time: seconds per layer (layer change, travel, retraction)")
    surface_time_s_mm: float = setting(
        0.052, min=0, doc="printable time: seconds per mm^2 of surface per mm of layer height "
                          "(walls: perimeters / wall speed)")
    volume_time_s_mm2: float = setting(
        0.0104, min=0, doc="printable time: seconds per mm^3 of part per mm of layer height "
                           "(infill and skins)")
    support_time_s_mm2: float = setting(
        0.0074, min=0, doc="printable time: seconds per mm^3 of support region per mm of layer "
                           "height (support at ~20 % density)")

    @property
    def printable(self) -> bool:
        return self.form == "printable"

    def check(self) -> None:
        if self.form == "paper" and self.k1 == 0 and self.k2 == 0:
            raise SettingsError("objective.k1 and objective.k2 are both 0: nothing to minimise")
        if self.printable and self.quality_s_mm3 == 0:
            raise SettingsError("objective.quality_s_mm3 = 0 with objective.form = printable: "
                                "nothing weighs against thick layers")


@dataclass(frozen=True)
class OptimizerSettings:
    iterations: int = setting(200, min=1, max=100_000, doc="GSO iterations")
    population: int = setting(20, min=3, max=10_000, doc="GSO members")
    seed: int = setting(1, min=0, doc="random seed; a seed gives one result")
    initial_head_angle_rad: float = setting(math.pi / 4, min=-10, max=10,
                                            doc="initial head angle of every member")
    head_constant_a: int = setting(
        0, min=0, max=1000, doc="a of eqs. 15/18; 0 means round(sqrt(dimensions + 1))")
    scrounger_fraction: float = setting(0.8, min=0, max=1,
                                        doc="share of the non-producers that scrounge (eq. 16)")
    seed_facet_normals: bool = setting(True, doc="start members on the dominant facet normals")
    polish: bool = setting(True, doc="refine the best point locally on the exact objective")
    fit_build_volume: bool = setting(True, doc="directions whose part does not fit are infeasible")
    normal_bins: int = setting(
        12, min=0, max=400,
        doc="cube-map bins per axis for the fast objective inside the search; 0 = exact")


@dataclass(frozen=True)
class SlicerSettings:
    adaptive: bool = setting(False, doc="adaptive layer plan (the paper's AAD) instead of uniform")
    cap_holes: bool = setting(
        True, doc="cap the holes of an open mesh before slicing, so every section is closed "
                  "(the optimizer sees the mesh as loaded)")
    adaptive_area_deviation: float = setting(
        0.05, above=0, max=1,
        doc="AAD: a layer may be as thick as keeps area(bottom xor top section) within this "
            "fraction of the bottom section's area (paper: 5 %)")
    adaptive_area_threshold_mm2: float = setting(
        0.28, min=0, doc="AAD: ... or within this absolute area (paper: 0.28 mm^2)")
    min_loop_area_mm2: float = setting(0.01, min=0, doc="smaller loops are dropped")
    precision_grid_mm: float = setting(
        1e-6, above=0, max=0.01,
        doc="every layer's region is made valid and its coordinates snapped to a grid of this "
            "size, once, at the slicer's output; later geometry (walls, infill, supports) works "
            "on that grid, which keeps it robust on self-intersecting meshes")
    gap_close_mm: float = setting(0.5, min=0, doc="open chains with a smaller gap are closed")
    gap_close_ratio: float = setting(
        0.05, min=0, max=1,
        doc="open chains whose gap is at most this fraction of their length are closed too "
            "(a scanned shell with a hole in its side); 0 = only slicer.gap_close_mm")
    measure_samples: int = setting(
        2, min=1, max=64,
        doc="cross-sections per layer for the measured volume error (rounded up to even: as "
            "many below the cut as above, at the Gauss-Radau heights)")


@dataclass(frozen=True)
class ToolpathSettings:
    """Walls, skins, infill, adhesion, travel (the ``toolpaths:`` section).

    Extrusion widths are factors of the nozzle diameter; line spacing follows
    the flow cross-section (a rectangle with semicircular ends), so
    ``spacing = w - h * (1 - pi/4)``.
    """

    perimeters: int = setting(2, min=0, max=50, doc="walls (loops) around every island")
    extrusion_width_factor: float = setting(1.125, min=0.5, max=3,
                                            doc="extrusion width = factor x nozzle")
    first_layer_width_factor: float = setting(1.125, min=0.5, max=3,
                                              doc="first-layer extrusion width = factor x nozzle")
    wall_order: str = setting("inner_first", choices=("inner_first", "outer_first"),
                              doc="print the outer wall last (inner_first) or first")
    seam_position: str = setting(
        "aligned", choices=("aligned", "rear", "nearest", "random"),
        doc="where wall loops start (PrusaSlicer's seam_position): aligned: at the seam of the "
            "layer below, so seams stack into one line (fresh ones in a concave corner); rear: "
            "at the back (largest Y); nearest: at the vertex nearest the nozzle; random: "
            "anywhere along the loop")
    thin_walls: bool = setting(True, doc="regions too thin for a wall get a single centre line")
    infill_percent: float = setting(20.0, min=0, max=100,
                                    doc="sparse infill density; 100 fills solid")
    infill_pattern: str = setting(
        "grid", choices=("rectilinear", "grid", "gyroid"),
        doc="sparse infill pattern: rectilinear (one direction a layer, alternating), grid "
            "(both every layer) or gyroid (the gyroid surface's section, its period set by "
            "the density; its lines are not joined)")
    skin_pattern: str = setting(
        "rectilinear", choices=("rectilinear", "monotonic"),
        doc="solid fill (top and bottom skins, small and 100 % solid islands): rectilinear "
            "(zigzags in the shortest tour) or monotonic (PrusaSlicer's: of two neighbouring "
            "lines the lower across them is always printed first, so no line is laid "
            "against the far side of a later one)")
    infill_angle_deg: float = setting(45.0, min=-180, max=180,
                                      doc="sparse and solid infill run at +/- this angle")
    infill_overlap_percent: float = setting(
        25.0, min=0, max=100, doc="sparse infill lines run on this % of a width into the walls "
                           "(measured along the line)")
    connect_infill: bool = setting(
        True, doc="join neighbouring sparse infill lines with a short extrusion inside the part "
                  "(at most two line spacings) instead of a travel")
    skin_overlap_percent: float = setting(
        0.0, min=0, max=100, doc="solid infill lines run on this % of a width into the walls "
                           "(along the line); 0 keeps 100 % infill volume-exact")
    solid_infill_below_area_mm2: float = setting(
        70.0, min=0, doc="an island whose infill area is smaller than this is filled solid")
    top_layers: int = setting(4, min=0,
                              doc="solid layers under a top surface (at least min_skin_thickness_mm)")
    bottom_layers: int = setting(3, min=0,
                                 doc="solid layers over a bottom surface (at least min_skin_thickness_mm)")
    min_skin_thickness_mm: float = setting(
        0.7, min=0, doc="top/bottom skins are at least this thick, whatever the layer heights")
    print_speed_mm_s: float = setting(60.0, above=0, doc="infill (and solid infill, "
                                                         "unless skin_speed_mm_s)")
    skin_speed_mm_s: float = setting(
        0.0, min=0, doc="solid infill (top and bottom skins); 0 = print_speed_mm_s; "
                        "PrusaSlicer's solid_infill_speed")
    wall_speed_mm_s: float = setting(45.0, above=0, doc="inner walls")
    outer_wall_speed_mm_s: float = setting(35.0, above=0, doc="outer walls (the visible surface)")
    travel_speed_mm_s: float = setting(150.0, above=0, doc="moves without extrusion")
    first_layer_speed_mm_s: float = setting(25.0, above=0, doc="every extrusion of layer 0")
    retract_length_mm: float = setting(0.8, min=0,
                                       doc="filament pulled back before a retracted travel")
    retract_speed_mm_s: float = setting(35.0, above=0,
                                        doc="speed of the retraction and of the un-retraction")
    retract_min_travel_mm: float = setting(
        1.5, min=0, doc="travels longer than this retract; shorter ones only when they "
                        "leave the part (cross a perimeter); with combing only travels that "
                        "leave the part retract")
    combing: bool = setting(
        True, doc="a travel that stays inside the layer's part does not retract, however long "
                  "(Cura's combing, PrusaSlicer's only_retract_when_crossing_perimeters); false: "
                  "travels longer than retract_min_travel_mm retract too")
    retract_layer_change: bool = setting(
        False, doc="the travel to each layer's first path retracts, whatever its length "
                   "(PrusaSlicer's retract_layer_change); false: as any other travel")
    z_hop_mm: float = setting(0.0, min=0, max=10, doc="lift on every retracted travel; 0 = off")
    adhesion: str = setting(
        "auto", choices=("auto", "skirt", "brim", "none"),
        doc="auto: a brim when the first-layer contact is small for the part's height "
            "(auto_brim_height_ratio), else a skirt")
    auto_brim_height_ratio: float = setting(
        2.5, above=0, max=100,
        doc="adhesion auto: a brim when the part is taller than this many times the diameter "
            "of a disc with its first-layer contact area")
    skirt_loops: int = setting(1, min=1, max=50,
                               doc="adhesion skirt: loops around the first layer")
    skirt_distance_mm: float = setting(6.0, min=0, max=100,
                                       doc="adhesion skirt: gap between the skirt and the part")
    brim_width_mm: float = setting(5.0, above=0, max=100,
                                   doc="adhesion brim: width of the loops attached to the part's first layer")
    resolution_mm: float = setting(
        0.02, min=0, max=1, doc="paths are simplified to it; no segment is shorter")
    repair_grid_mm: float = setting(
        0.001, above=0, max=0.1,
        doc="a layer whose geometry GEOS fails on is made valid, snapped to a grid of this "
            "size (10x, 100x if need be) and done again; each repair is a warning naming "
            "the layer")
    workers: int = setting(
        0, min=0, max=64,
        doc="processes for the per-layer work of the support, toolpath and writer stages and "
            "the measured volume error; 0 = auto: the CPUs slicerd may run on (at most 8); "
            "1 = all in one process. The G-code is the same whatever the number")


@dataclass(frozen=True)
class SupportSettings:
    """Support under overhangs and bridges over short gaps (the ``support:`` section).

    A layer needs support where it reaches further than ``h * tan(angle_deg)``
    beyond the layer below; a gap narrower than ``max_bridge_mm`` anchored on
    both sides is bridged instead (``enabled: auto``).
    """

    enabled: str = setting(
        "auto", choices=("auto", "on", "off"),
        doc="auto: support where an overhang needs it, gaps shorter than max_bridge_mm "
            "bridged; on: support under every overhang, bridges too; off: none")
    buildplate_only: bool = setting(False, doc="support only where it stands on the bed, "
                                               "never on the part")
    angle_deg: float = setting(50.0, min=0, max=89,
                               doc="overhang angle from vertical beyond which support is "
                                   "needed (Cura's 50)")
    xy_distance_mm: float = setting(0.7, min=0, max=10,
                                    doc="horizontal gap between support and the part")
    z_distance_mm: float = setting(
        0.2, min=0, max=5, doc="vertical gap between the support's top and the part above; "
                               "rounded up to whole layers")
    spacing_mm: float = setting(2.5, above=0, max=50, doc="line spacing of the sparse body")
    interface_layers: int = setting(3, min=0, max=20,
                                    doc="dense layers at the top of the support, under the part")
    interface_spacing_mm: float = setting(0.7, above=0, max=10,
                                          doc="line spacing of the interface layers")
    expand_mm: float = setting(
        0.3, min=0, max=10, doc="overhangs are grown by this (at least h * tan(angle_deg) + "
                                "0.05) inside their layer, so the crescents of a gentle slope "
                                "merge into one area; 0 = not at all")
    closing_radius_mm: float = setting(
        2.0, min=0, max=20, doc="support areas closer than twice this are merged into one "
                                "(a morphological closing, PrusaSlicer's "
                                "support_material_closing_radius, round): one island and one "
                                "sheath instead of many small ones, the body's lines only "
                                "where support is needed; 0 = not at all")
    min_area_mm2: float = setting(1.0, min=0,
                                  doc="support islands smaller than this (after merging) "
                                      "are dropped")
    speed_mm_s: float = setting(50.0, above=0, doc="sparse support body")
    interface_speed_mm_s: float = setting(40.0, above=0,
                                          doc="dense interface layers under the part")
    flow_percent: float = setting(100.0, min=10, max=200,
                                  doc="support and interface flow, % of a normal line's")
    bridges: bool = setting(True, doc="print skin over air anchored on both sides as straight "
                                      "bridge lines across the shortest span")
    max_bridge_mm: float = setting(
        8.0, min=0, max=100, doc="a gap narrower than this, anchored on both sides, is "
                                 "bridged and (enabled: auto) needs no support")
    bridge_speed_mm_s: float = setting(25.0, above=0, doc="bridge lines over air")
    bridge_flow_percent: float = setting(100.0, min=10, max=200,
                                         doc="bridge flow, % of a normal line's")
    much_support_percent: float = setting(
        30.0, min=0, doc="warn when the support volume exceeds this % of the part's volume")


_TEMPLATE_VARIABLES = (
    "nozzle_temp_c", "first_layer_nozzle_temp_c", "bed_temp_c", "first_layer_bed_temp_c",
    "bed_x_mm", "bed_y_mm", "max_z_mm", "layer_height_mm", "first_layer_height_mm",
    "nozzle_diameter_mm", "filament_diameter_mm", "print_height_mm", "layer_count",
    "printer_name", "travel_speed_mm_min")

DEFAULT_START_GCODE = (
    "M140 S{first_layer_bed_temp_c} ; bed heating, no wait\n"
    "M104 S{first_layer_nozzle_temp_c} ; nozzle heating, no wait\n"
    "G28 ; home all axes\n"
    "M190 S{first_layer_bed_temp_c} ; wait for the bed\n"
    "M109 S{first_layer_nozzle_temp_c} ; wait for the nozzle\n"
    "G90 ; absolute XYZ\n"
    "G1 Z5 F{travel_speed_mm_min} ; lift off the bed")

DEFAULT_END_GCODE = (
    "M104 S0 ; nozzle off\n"
    "M140 S0 ; bed off\n"
    "M107 ; fan off\n"
    "G91\n"
    "G1 Z10 F600 ; lift the nozzle off the part\n"
    "G90\n"
    "G1 X0 Y{bed_y_mm} F{travel_speed_mm_min} ; present the part\n"
    "M84 ; motors off")


MAX_THUMBNAIL_PX = 1024
_THUMBNAIL_SIZE = re.compile(r"\s*(\d+)\s*[xX]\s*(\d+)\s*(?:/\s*(\w+)\s*)?")


def parse_thumbnail_size(text: str) -> tuple[int, int]:
    """``"300x300"`` (or PrusaSlicer's ``"300x300/PNG"``) -> ``(300, 300)``;
    :class:`SettingsError` naming ``gcode.thumbnails`` otherwise."""
    match = _THUMBNAIL_SIZE.fullmatch(text)
    if match is None:
        raise SettingsError(f"gcode.thumbnails: {text!r}: expected WIDTHxHEIGHT in pixels, "
                            "e.g. 300x300")
    if match.group(3) is not None and match.group(3).upper() != "PNG":
        raise SettingsError(f"gcode.thumbnails: {text!r}: only PNG thumbnails are written")
    width, height = int(match.group(1)), int(match.group(2))
    if not (1 <= width <= MAX_THUMBNAIL_PX and 1 <= height <= MAX_THUMBNAIL_PX):
        raise SettingsError(f"gcode.thumbnails: {text!r}: each side must be 1 to "
                            f"{MAX_THUMBNAIL_PX} pixels")
    return width, height


def template_fields(template: str) -> list[str]:
    """The ``{name}`` variables a G-code template uses (``{{`` escapes a brace)."""
    import string
    return [name for _, name, _, _ in string.Formatter().parse(template) if name is not None]


@dataclass(frozen=True)
class GcodeSettings:
    """Marlin G-code: temperatures, fan, templates, motion limits (the ``gcode:`` section).

    ``start_gcode`` / ``end_gcode`` are templates: ``{bed_temp_c}``,
    ``{layer_height_mm}``, ... (see ``template_variables``) are filled in.
    If the start template lacks M190/M109 or G28 the writer adds them in
    front, so nothing moves before homing and heating.
    The limits are written as M201/M203/M204/M205 so the printer plans with
    the values the time estimate used. Cooling (minimum layer time, the fan
    by layer time) is :mod:`gcode.cooling`'s.
    """

    nozzle_temp_c: float = setting(210.0, min=0, max=450,
                                   doc="nozzle temperature from the second layer on")
    first_layer_nozzle_temp_c: float = setting(215.0, min=0, max=450,
                                               doc="nozzle temperature for the first layer")
    bed_temp_c: float = setting(60.0, min=0, max=150,
                                doc="bed temperature from the second layer on")
    first_layer_bed_temp_c: float = setting(60.0, min=0, max=150,
                                            doc="bed temperature for the first layer")
    relative_e: bool = setting(False, doc="M83 instead of M82")
    min_layer_time_s: float = setting(
        10.0, min=0, max=3600,
        doc="a layer that would print faster is slowed down to last this long: its "
            "extrusions, the fastest first, not below min_print_speed_mm_s (bridges keep their "
            "speed); PrusaSlicer's slowdown_below_layer_time; 0 = off")
    min_print_speed_mm_s: float = setting(
        15.0, above=0, doc="min_layer_time_s slows no extrusion below this speed")
    fan_below_layer_time_s: float = setting(
        60.0, min=0, max=3600,
        doc="a layer shorter than this runs the fan between min_fan_percent (at this time) "
            "and max_fan_percent (at min_layer_time_s and below)")
    min_fan_percent: float = setting(
        100.0, min=0, max=100,
        doc="part fan on layers of fan_below_layer_time_s and longer (with fan_always_on)")
    max_fan_percent: float = setting(100.0, min=0, max=100,
                                     doc="part fan on layers of min_layer_time_s and shorter")
    fan_always_on: bool = setting(
        True, doc="long layers run the fan at min_fan_percent; false: off on them")
    fan_start_layer: int = setting(
        1, min=0, doc="the fan is off below this layer index (0 = first), bridges too; "
                      "PrusaSlicer's disable_fan_first_layers")
    full_fan_layer: int = setting(
        0, min=0,
        doc="the fan ramps up linearly from fan_start_layer to this layer index (PrusaSlicer's "
            "full_fan_speed_layer): at layer n, fan_start_layer <= n < full_fan_layer - 1, the "
            "layer's and the bridges' fan are scaled by (n + 1 - fan_start_layer) / "
            "(full_fan_layer - fan_start_layer); 0 = no ramp")
    fan_pwm_exact: bool = setting(
        False, doc="M106 S as the percentage times 2.55 with its decimals (S84.15 for 33 %), as "
                   "PrusaSlicer writes it; false: rounded to a whole number (S84)")
    bridge_fan_percent: float = setting(
        100.0, min=0, max=100, doc="part fan while printing bridges, where it is more than "
                                   "the layer's")
    start_gcode: str = setting(DEFAULT_START_GCODE, doc="template run before the first layer")
    end_gcode: str = setting(DEFAULT_END_GCODE, doc="template run after the last layer")
    before_layer_gcode: str = setting("", doc="template run before each layer's ;LAYER_CHANGE "
                                              "(template_language prusaslicer)")
    layer_gcode: str = setting("", doc="template run after each layer's change "
                                       "(template_language prusaslicer)")
    template_language: str = setting(
        "slicerd", choices=("slicerd", "prusaslicer"),
        doc="slicerd: {name} variables (template_variables); prusaslicer: PrusaSlicer's macro "
            "language ([key], {expression}, {if}...{endif}; docs/profiles.md) on "
            "template_values and the print's values (layer_z, max_layer_z, ...)")
    template_values: tuple[str, ...] = setting(
        (), doc="template_language prusaslicer: the PrusaSlicer options the templates read, "
                "'key = value' as in its INI (slicerd profile import writes them)")
    max_acceleration_mm_s2: float = setting(1000.0, above=0, doc="printing moves (M204 P)")
    travel_acceleration_mm_s2: float = setting(1500.0, above=0, doc="travel moves (M204 T)")
    retract_acceleration_mm_s2: float = setting(1000.0, above=0, doc="E-only moves (M204 R)")
    default_acceleration_mm_s2: float = setting(
        0.0, min=0,
        doc="per-feature accelerations on (PrusaSlicer's default_acceleration): every "
            "extrusion path runs at its feature's acceleration below, each set by an M204 where "
            "it changes, and the moves between paths at this one; every value is capped at "
            "max_acceleration_mm_s2, and the estimate uses the same; 0 = off (every printing "
            "move at max_acceleration_mm_s2)")
    first_layer_acceleration_mm_s2: float = setting(
        0.0, min=0, doc="with default_acceleration_mm_s2: every path of the first layer; "
                        "0 = by feature, as the other layers")
    perimeter_acceleration_mm_s2: float = setting(
        0.0, min=0, doc="with default_acceleration_mm_s2: walls; 0 = the default")
    bridge_acceleration_mm_s2: float = setting(
        0.0, min=0, doc="with default_acceleration_mm_s2: bridges; 0 = the default")
    infill_acceleration_mm_s2: float = setting(
        0.0, min=0, doc="with default_acceleration_mm_s2: infill and skin; 0 = the default")
    acceleration_word: str = setting(
        "P", choices=("P", "S"),
        doc="the per-feature M204's letter: P sets the printing acceleration (Marlin 2, "
            "RepRapFirmware, Klipper), travels keep travel_acceleration_mm_s2; S (Marlin 1, "
            "PrusaSlicer's 'marlin' flavour) sets printing and travel at once, so travels run at "
            "the default acceleration (within travel_acceleration_mm_s2)")
    max_feedrate_xy_mm_s: float = setting(300.0, above=0, doc="per axis (M203 X Y)")
    max_feedrate_z_mm_s: float = setting(12.0, above=0, doc="M203 Z")
    max_feedrate_e_mm_s: float = setting(120.0, above=0, doc="M203 E")
    junction_deviation_mm: float = setting(0.013, min=0, max=1,
                                           doc="Marlin junction deviation (M205 J)")
    write_machine_limits: bool = setting(True, doc="emit M201/M203/M204/M205 from these values")
    progress: bool = setting(True, doc="M73 progress and remaining time at each layer")
    thumbnails: tuple[str, ...] = setting(
        ("48x48", "300x300"),
        doc="pictures of the part as placed on the bed, written near the top of the G-code as "
            "PrusaSlicer's PNG thumbnails (read by OctoPrint, Moonraker, PrusaLink), "
            f"WIDTHxHEIGHT pixels each (1 to {MAX_THUMBNAIL_PX}), in this order; [] writes none")

    @property
    def thumbnail_sizes(self) -> tuple[tuple[int, int], ...]:
        """``thumbnails`` as (width_px, height_px) pairs."""
        return tuple(parse_thumbnail_size(text) for text in self.thumbnails)

    def check(self) -> None:
        self.thumbnail_sizes            # noqa: B018 - raises SettingsError naming the key
        if self.template_language == "prusaslicer":
            return          # daemon/config.py expands them once (gcode.placeholders)
        for key in ("before_layer_gcode", "layer_gcode"):
            if getattr(self, key):
                raise SettingsError(f"gcode.{key}: needs template_language prusaslicer")
        for key in ("start_gcode", "end_gcode"):
            text = getattr(self, key)
            try:
                names = template_fields(text)
            except ValueError as exc:
                raise SettingsError(f"gcode.{key}: bad template: {exc}") from None
            for name in names:
                if name not in _TEMPLATE_VARIABLES:
                    raise SettingsError(
                        f"gcode.{key}: unknown variable {{{name}}}; known: "
                        + ", ".join(_TEMPLATE_VARIABLES))

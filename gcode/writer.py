"""G-code out: toolpaths -> machine moves -> Marlin G-code text.

:func:`build_program` turns ordered :class:`gcode.types.Toolpaths` into a
:class:`gcode.types.MoveProgram` (arrays of moves: where, how fast, how much
filament, what for). The filament of an extrusion segment of length ``L`` at
width ``w`` and layer height ``h`` is::

    E = L * h * (w - h * (1 - pi/4)) / (pi * d^2 / 4)

(the line's cross-section is a rectangle with semicircular ends; ``d`` the
filament diameter). Travels retract (and z-hop) where the toolpaths say.

:func:`render_gcode` writes the program as Marlin G-code: a header (slicerd's
version, build direction and angles, layer height, Y, modelled and measured
volume error, estimated time, filament), machine limits (M201/M203/M204/M205,
so the printer plans with the values the estimate used), heat-up and homing
before any move, the start template, per layer ``;LAYER_CHANGE`` ``;Z:``
``;HEIGHT:`` and ``M73`` progress, ``;TYPE:`` comments (WALL-OUTER,
WALL-INNER, SKIN, FILL, SKIRT, SUPPORT, SUPPORT-INTERFACE, BRIDGE, as Cura
writes them), the fan by layer time (:mod:`gcode.cooling`: set at a layer's
first extrusion and around bridges, where it changes) and second-layer
temperatures, and the end template.

Every string the header or a template takes from a file name, a sidecar or a
model (the model's name, the printer's name, the header lines) goes through
:func:`gcode.errors.safe_text`: one printable line, so no G-code line ever
comes from a name.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from gcode import __version__
from gcode.cooling import bridge_fan_percent, fan_command, layer_fan_percents
from gcode.errors import InputError, safe_text
from gcode.estimate import commanded_accelerations
from gcode.placeholders import (PlaceholderError, expand, layer_variables, print_variables,
                                template_config)
from gcode.settings import GcodeSettings, PrinterSettings, ToolpathSettings, template_fields
from gcode.tolerances import ZERO_DURATION_S, ZERO_LENGTH_MM
from gcode.toolpaths import line_area_mm2
from gcode.types import MOVE_KINDS, NON_MODEL_KINDS, PATH_KINDS, MoveProgram, Toolpaths, frozen_array

#: ``;TYPE:`` names (Cura's, which viewers and hosts read).
TYPE_NAMES = {"wall-outer": "WALL-OUTER", "wall-inner": "WALL-INNER", "thin-wall": "WALL-INNER",
              "skin": "SKIN", "infill": "FILL", "skirt": "SKIRT", "brim": "SKIRT",
              "support": "SUPPORT", "support-interface": "SUPPORT-INTERFACE", "bridge": "BRIDGE"}

_K = {name: i for i, name in enumerate(MOVE_KINDS)}
_START_XYZ = (0.0, 0.0, 5.0)   # where the default start template leaves the head (after G1 Z5)


def filament_area_mm2(printer: PrinterSettings) -> float:
    return math.pi * printer.filament_diameter_mm ** 2 / 4.0


def path_layer_of(paths) -> np.ndarray:
    return np.array([lt.index for lt, _, _ in paths], dtype=np.int32)


def build_program(toolpaths: Toolpaths, settings: ToolpathSettings,
                  printer: PrinterSettings) -> MoveProgram:
    """Every move of the print in order (no G-code text yet).

    All paths' segments, and the travel, retract and z moves in front of each
    path, are laid into the arrays at once.
    """
    fil = filament_area_mm2(printer)
    r_len, r_speed = settings.retract_length_mm, settings.retract_speed_mm_s
    hop, travel = settings.z_hop_mm, settings.travel_speed_mm_s
    k_retract, k_unretract, k_z, k_travel = _K["retract"], _K["unretract"], _K["z"], _K["travel"]
    paths = [(lt, n, path) for lt in toolpaths.layers for n, path in enumerate(lt.paths)]
    paths = [pp for pp in paths if len(pp[2].points) >= 2]
    for _ in range(2):                            # twice at most: once more without empty paths
        if not paths:
            empty = np.zeros(0)
            return MoveProgram(frozen_array(np.zeros((0, 3))), frozen_array(empty),
                               frozen_array(empty), frozen_array(np.zeros(0, np.int8)),
                               frozen_array(np.zeros(0, np.int32)), _START_XYZ, (), ())
        points = [path.points for _, _, path in paths]
        n_points = np.array([len(pt) for pt in points])
        all_pts = np.concatenate(points)
        seg_len = np.hypot(*np.diff(all_pts, axis=0).T)
        point_path = np.repeat(np.arange(len(paths)), n_points)
        is_seg = np.r_[point_path[1:] == point_path[:-1]] & (seg_len > 0)
        has_seg = np.bincount(point_path[1:][is_seg], minlength=len(paths)) > 0
        if has_seg.all():
            break
        paths = [pp for pp, keep in zip(paths, has_seg) if keep]   # paths that go nowhere
    seg_idx = np.flatnonzero(is_seg) + 1          # index of each segment's end point
    seg_path = point_path[seg_idx]
    segs_per_path = np.bincount(seg_path, minlength=len(paths))
    last_of_path = np.cumsum(n_points) - 1

    # Before each path, in this order and where needed: retract, lift (to the layer,
    # plus the hop when retracting), XY travel, lower to the layer, unretract.
    # Every path ends unretracted, so whether to retract depends on its own flag only.
    n_paths = len(paths)
    starts = all_pts[np.cumsum(n_points) - n_points]
    ends = all_pts[last_of_path]
    layer_z = np.array([lt.z_mm for lt, _, _ in paths])
    retract = np.array([bool(lt.retract[n]) for lt, n, _ in paths]) & (r_len > 0)
    first = np.r_[True, path_layer_of(paths)[1:] != path_layer_of(paths)[:-1]]
    prev_xy = np.vstack([np.array(_START_XYZ[:2]), ends[:-1]])
    prev_z = np.r_[_START_XYZ[2], layer_z[:-1]]
    lift = np.where(first | retract, layer_z + np.where(retract, hop, 0.0), prev_z)
    up = lift > prev_z + ZERO_LENGTH_MM
    travel_z = np.where(up, lift, prev_z)
    moved = np.abs(starts - prev_xy).max(axis=1) > ZERO_LENGTH_MM
    down = np.abs(travel_z - layer_z) > ZERO_LENGTH_MM
    # (n_paths, 5) candidate moves
    mask = np.stack([retract, up, moved, down, retract], axis=1)
    cx = np.stack([prev_xy[:, 0], prev_xy[:, 0], starts[:, 0], starts[:, 0], starts[:, 0]], axis=1)
    cy = np.stack([prev_xy[:, 1], prev_xy[:, 1], starts[:, 1], starts[:, 1], starts[:, 1]], axis=1)
    cz = np.stack([prev_z, travel_z, travel_z, layer_z, layer_z], axis=1)
    ce = np.zeros((n_paths, 5))
    ce[:, 0], ce[:, 4] = -r_len, r_len
    cf = np.empty((n_paths, 5))
    cf[:, [0, 4]] = r_speed
    cf[:, 1:4] = travel
    ck = np.broadcast_to(np.array([k_retract, k_z, k_travel, k_z, k_unretract], dtype=np.int8),
                         (n_paths, 5))
    n_pre = mask.sum(axis=1)
    tail = r_len > 0
    block = n_pre + segs_per_path                 # moves per path
    block_start = np.cumsum(block) - block
    total = int(block.sum()) + int(tail)
    xyz = np.empty((total, 3))
    e = np.empty(total)
    feed = np.empty(total)
    kind = np.empty(total, dtype=np.int8)
    layer = np.empty(total, dtype=np.int32)
    path_layer = np.array([lt.index for lt, _, _ in paths], dtype=np.int32)
    # extrusion segments
    first_seg = np.cumsum(segs_per_path) - segs_per_path
    seg_rank = np.arange(len(seg_idx)) - first_seg[seg_path]
    dest = block_start[seg_path] + n_pre[seg_path] + seg_rank
    path_area = np.array([line_area_mm2(path.width_mm, lt.height_mm) for lt, _, path in paths])
    path_speed = np.array([path.speed_mm_s for _, _, path in paths])
    path_kind = np.array([_K[path.kind] for _, _, path in paths], dtype=np.int8)
    xyz[dest, :2] = all_pts[seg_idx]
    xyz[dest, 2] = layer_z[seg_path]
    e[dest] = seg_len[seg_idx - 1] * path_area[seg_path] / fil * printer.extrusion_multiplier
    feed[dest] = path_speed[seg_path]
    kind[dest] = path_kind[seg_path]
    layer[dest] = path_layer[seg_path]
    # travel, retract and z moves
    rank = np.cumsum(mask, axis=1) - 1
    pre_dest = (block_start[:, None] + rank)[mask]
    xyz[pre_dest, 0] = cx[mask]
    xyz[pre_dest, 1] = cy[mask]
    xyz[pre_dest, 2] = cz[mask]
    e[pre_dest] = ce[mask]
    feed[pre_dest] = cf[mask]
    kind[pre_dest] = ck[mask]
    layer[pre_dest] = np.broadcast_to(path_layer[:, None], (n_paths, 5))[mask]
    if tail:                                       # end retracted
        xyz[-1] = (ends[-1, 0], ends[-1, 1], layer_z[-1])
        e[-1], feed[-1], kind[-1], layer[-1] = -r_len, r_speed, k_retract, path_layer[-1]
    return MoveProgram(
        xyz=frozen_array(xyz), e_mm=frozen_array(e), feed_mm_s=frozen_array(feed),
        kind=frozen_array(kind), layer=frozen_array(layer), start_xyz=_START_XYZ,
        layer_z_mm=tuple(lt.z_mm for lt in toolpaths.layers),
        layer_height_mm=tuple(lt.height_mm for lt in toolpaths.layers),
        layer_index=tuple(lt.index for lt in toolpaths.layers))


@dataclass(frozen=True)
class HeaderInfo:
    """What the header says about the job (filled by the pipeline)."""

    model_name: str
    facets: int
    direction: tuple[float, float, float]
    theta1_deg: float
    theta2_deg: float
    layer_height_mm: float
    first_layer_height_mm: float
    layer_count: int
    plan_kind: str
    objective: float
    volume_error_modelled_mm3: float
    volume_error_measured_mm3: float | None
    mesh_volume_mm3: float
    method: str
    orientation: str = ""        # one header line each: the optimizer's terms,
    support: str = ""            # the support stage's figures,
    bridges: str = ""            # the bridges', and the first layer's contact and adhesion
    adhesion: str = ""
    thumbnails: tuple[str, ...] = ()   # PrusaSlicer's thumbnail comment lines (gcode.thumbnails)


@dataclass(frozen=True)
class GcodeStats:
    seconds: float
    filament_mm: float          # net filament fed (retractions cancel out)
    filament_cm3: float
    filament_g: float
    model_filament_mm: float    # without skirt/brim/support
    lines: int
    support_filament_mm: float = 0.0   # support and support interface


def program_stats(program: MoveProgram, times_s: np.ndarray, printer: PrinterSettings,
                  lines: int = 0) -> GcodeStats:
    e = np.asarray(program.e_mm)
    kind = np.asarray(program.kind)
    extruding = kind < len(PATH_KINDS)
    model = extruding & ~np.isin(kind, [_K[k] for k in NON_MODEL_KINDS])
    support = np.isin(kind, [_K["support"], _K["support-interface"]])
    fil = filament_area_mm2(printer)
    total = float(e[extruding].sum())
    cm3 = total * fil / 1000.0
    return GcodeStats(seconds=float(np.sum(times_s)), filament_mm=total, filament_cm3=cm3,
                      filament_g=cm3 * printer.filament_density_g_cm3,
                      model_filament_mm=float(e[model].sum()), lines=lines,
                      support_filament_mm=float(e[support].sum()))


def format_duration(seconds: float) -> str:
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    out = (f"{d}d " if d else "") + (f"{h}h " if d or h else "") + f"{m}m {s}s"
    return out


def template_values(printer: PrinterSettings, gcode: GcodeSettings, toolpaths: ToolpathSettings,
                    layer_height_mm: float, print_height_mm: float, layer_count: int) -> dict:
    return {
        "nozzle_temp_c": f"{gcode.nozzle_temp_c:g}",
        "first_layer_nozzle_temp_c": f"{gcode.first_layer_nozzle_temp_c:g}",
        "bed_temp_c": f"{gcode.bed_temp_c:g}",
        "first_layer_bed_temp_c": f"{gcode.first_layer_bed_temp_c:g}",
        "bed_x_mm": f"{printer.bed_x_mm:g}", "bed_y_mm": f"{printer.bed_y_mm:g}",
        "max_z_mm": f"{printer.max_z_mm:g}",
        "layer_height_mm": f"{layer_height_mm:g}",
        "first_layer_height_mm": f"{printer.first_layer_height_mm:g}",
        "nozzle_diameter_mm": f"{printer.nozzle_diameter_mm:g}",
        "filament_diameter_mm": f"{printer.filament_diameter_mm:g}",
        "print_height_mm": f"{print_height_mm:.3f}",
        "layer_count": str(layer_count),
        "printer_name": safe_text(printer.name),
        "travel_speed_mm_min": f"{toolpaths.travel_speed_mm_s * 60:.0f}",
    }


def fill_template(template: str, values: dict) -> str:
    missing = [n for n in template_fields(template) if n not in values]
    if missing:  # settings.check() refuses these at load time; a bug if we get here
        raise KeyError(f"template variables without values: {missing}")
    return template.format(**values)


def _prusaslicer_templates(program: MoveProgram, header: HeaderInfo, printer: PrinterSettings,
                           gcode: GcodeSettings):
    """``custom(key, layer, z_mm)``: the template ``gcode.<key>`` expanded in PrusaSlicer's
    macro language on ``gcode.template_values`` and this print's values (the first layer's
    bounding box, the layer count, layer_num / layer_z / max_layer_z); a template the print
    cannot expand is the user's :class:`InputError` naming it."""
    base = dict(template_config(gcode.template_values))
    first = program.layer == 0 if len(program) else np.zeros(0, dtype=bool)
    xy = np.asarray(program.xyz)[first & (np.asarray(program.e_mm) > 0)][:, :2] \
        if len(program) else np.zeros((0, 2))
    if len(xy) == 0:
        xy = np.array([[printer.bed_x_mm / 2, printer.bed_y_mm / 2]])
    origin = np.array([printer.bed_origin_x_mm, printer.bed_origin_y_mm])
    xy = xy + origin
    base.update(print_variables(
        bed_min_xy=tuple(origin), bed_max_xy=tuple(origin + (printer.bed_x_mm, printer.bed_y_mm)),
        first_layer_min_xy=tuple(xy.min(axis=0)), first_layer_max_xy=tuple(xy.max(axis=0)),
        layer_count=len(program.layer_z_mm), input_filename=header.model_name))
    highest = np.maximum.accumulate(program.layer_z_mm) if program.layer_z_mm else ()

    def custom(key: str, layer: int, z_mm: float) -> str:
        config = dict(base)
        top = float(highest[layer]) if len(highest) and key != "start_gcode" else 0.0
        config.update(layer_variables(layer, z_mm, top))
        try:
            return expand(getattr(gcode, key), config.get)
        except PlaceholderError as exc:
            raise InputError(f"gcode.{key}: {exc}") from None
    return custom


def _has_command(text: str, command: str) -> bool:
    pattern = re.compile(rf"^\s*{command}(?![0-9])", re.IGNORECASE | re.MULTILINE)
    code_only = "\n".join(line.split(";", 1)[0] for line in text.splitlines())
    return bool(pattern.search(code_only))


def _fmt(v: float, digits: int) -> str:
    text = f"{v:.{digits}f}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    if text in ("-0", ""):
        text = "0"
    return text


def _layer_header(n: int, z_mm: float, h_mm: float, done_s: float, total_s: float,
                  gcode: GcodeSettings, custom=None) -> str:
    """A layer's change; ``custom(key, n, z_mm)`` expands ``before_layer_gcode`` (put in
    front) and ``layer_gcode`` (put after) where there are any."""
    lines = [";LAYER_CHANGE", f";Z:{_fmt(z_mm, 3)}", f";HEIGHT:{_fmt(h_mm, 3)}", f";LAYER:{n}"]
    if custom is not None and gcode.before_layer_gcode:
        lines.insert(0, custom("before_layer_gcode", n, z_mm))
    if gcode.progress:
        lines.append(f"M73 P{int(100 * done_s / total_s)} R{int(math.ceil((total_s - done_s) / 60))}")
    if not gcode.relative_e:
        lines.append("G92 E0")
    if n == 1:
        if gcode.nozzle_temp_c != gcode.first_layer_nozzle_temp_c:
            lines.append(f"M104 S{gcode.nozzle_temp_c:g}")
        if gcode.bed_temp_c != gcode.first_layer_bed_temp_c:
            lines.append(f"M140 S{gcode.bed_temp_c:g}")
    if custom is not None and gcode.layer_gcode:
        lines.append(custom("layer_gcode", n, z_mm))
    return "\n".join(lines)


_ROWS_PER_BLOCK = 8192     # moves formatted together (a worker formats blocks of them)


def _without_leading_zeros(text: str, letter: str) -> str:
    """``text`` with the zero before the point of every ``letter`` word dropped
    (``E0.0234`` -> ``E.0234``, ``E-0.8`` -> ``E-.8``), as PrusaSlicer writes them;
    every firmware's strtod reads them."""
    return text.replace(f" {letter}0.", f" {letter}.").replace(f" {letter}-0.", f" {letter}-.")


def _render_moves(program: MoveProgram, times_s: np.ndarray, total_s: float,
                  gcode: GcodeSettings, workers: int = 1,
                  custom=None, origin_xy: tuple[float, float] = (0.0, 0.0)) -> tuple[list[str], int]:
    """The G1 lines of the program with layer headers and ``;TYPE:`` comments in front,
    as blocks of lines joined by newlines (formatted on ``workers`` processes, in
    blocks of :data:`_ROWS_PER_BLOCK` moves), and the number of lines in them."""
    m = len(program)
    if m == 0:
        return [], 0
    xyz = np.asarray(program.xyz)
    if origin_xy != (0.0, 0.0):         # the bed's corner in machine coordinates
        xyz = xyz + np.array([origin_xy[0], origin_xy[1], 0.0])
    e = np.asarray(program.e_mm)
    feed = np.asarray(program.feed_mm_s)
    kind = np.asarray(program.kind).astype(np.int64)
    layer = np.asarray(program.layer).astype(np.int64)
    n_path_kinds = len(PATH_KINDS)
    layer_start = np.r_[True, layer[1:] != layer[:-1]]
    if gcode.relative_e:
        e_out = e
    else:  # absolute E, reset by G92 E0 at each layer: running sum within the layer
        csum = np.cumsum(e)
        first = np.maximum.accumulate(np.where(layer_start, np.arange(m), 0))
        e_out = csum - (csum[first] - e[first])
    ext = kind < n_path_kinds
    eonly = (kind == _K["retract"]) | (kind == _K["unretract"])
    zmove = kind == _K["z"]
    # each move's form: 0 extrusion (X Y E), 1 travel (X Y), 2 E only, 3 Z only
    form = np.where(ext, 0, np.where(eonly, 2, np.where(zmove, 3, 1)))
    forms = ("G1 X%.3f Y%.3f E%.5f", "G1 X%.3f Y%.3f", "G1 E%.5f", "G1 Z%.3f")
    # each move's numbers in line order: (m, 3) with the ones its form writes
    values = np.empty((m, 3))
    values[:, 0] = np.where(form == 2, e_out, np.where(form == 3, xyz[:, 2], xyz[:, 0]))
    values[:, 1] = xyz[:, 1]
    values[:, 2] = e_out
    written = np.array([[True, True, True], [True, True, False], [True, False, False],
                        [True, False, False]])[form]

    # F only where the speed changes (Marlin keeps the last F)
    f_change = np.r_[True, feed[1:] != feed[:-1]]
    speeds = np.unique(feed[f_change])
    f_text = [""] + [f" F{_fmt(f * 60.0, 1)}" for f in speeds.tolist()]
    speed_code = np.where(f_change, np.searchsorted(speeds, feed) + 1, 0)
    # one line template per (form, speed code); a move's is templates[line_code]
    templates = np.array([f + t for f in forms for t in f_text], dtype=object)
    line_code = form * len(f_text) + speed_code
    # ;TYPE: where the extrusion type changes (and at the first extrusion of a layer)
    type_code = np.array([list(TYPE_NAMES.values()).index(TYPE_NAMES[k]) for k in PATH_KINDS])
    type_names = list(TYPE_NAMES.values())
    ext_idx = np.flatnonzero(ext)
    prefix: dict[int, str] = {}
    order = program.layer_index or tuple(sorted(set(np.unique(layer).tolist())))
    positions = {int(v): n for n, v in enumerate(order)}
    if len(ext_idx):
        t = type_code[kind[ext_idx]]
        lay = layer[ext_idx]
        change = np.r_[True, (t[1:] != t[:-1]) | (lay[1:] != lay[:-1])]
        bridge = type_names.index("BRIDGE")
        # the fan, set where it changes: at a layer's first extrusion, a bridge's start and end
        layer_fan = layer_fan_percents(program, gcode)
        fan_now = 0                                   # the header's M107
        for i, tc, n in zip(ext_idx[change].tolist(), t[change].tolist(),
                            lay[change].tolist()):
            at = positions[int(n)]
            fan = (bridge_fan_percent(layer_fan[at], at, gcode) if tc == bridge
                   else layer_fan[at])
            prefix[i] = (fan_command(fan, gcode.fan_pwm_exact) + "\n" if fan != fan_now else "") \
                + f";TYPE:{type_names[tc]}"
            fan_now = fan
    cum_t = np.cumsum(times_s) if len(times_s) == m else np.zeros(m)
    # a layer without any move (an empty region) gets no header; positions stay the plan's
    for i in np.flatnonzero(layer_start).tolist():
        n = positions[int(layer[i])]
        done = float(cum_t[i - 1]) if i > 0 else 0.0
        head = _layer_header(n, program.layer_z_mm[n], program.layer_height_mm[n], done, total_s,
                             gcode, custom)
        prefix[i] = head + ("\n" + prefix[i] if i in prefix else "")
    # the per-feature acceleration, set where it changes (gcode.estimate's rule)
    accel = commanded_accelerations(program, gcode)
    if accel is not None:
        for i in np.flatnonzero(np.r_[True, accel[1:] != accel[:-1]]).tolist():
            command = f"M204 {gcode.acceleration_word}{float(accel[i]):g}"
            prefix[i] = (prefix[i] + "\n" if i in prefix else "") + command
    prefixed = np.array(sorted(prefix), dtype=np.int64)
    prefix_lines = sum(text.count("\n") + 1 for text in prefix.values())

    def text_of(block: int) -> str:
        """Moves [block * size, (block + 1) * size) as G-code lines (their G1, F and the
        comments and commands in front), joined: one template a block, filled by one
        formatting call, so neither the workers nor this process handle a Python
        string per move."""
        a, b = block * _ROWS_PER_BLOCK, min((block + 1) * _ROWS_PER_BLOCK, m)
        rows = templates[line_code[a:b]]
        lo, hi = np.searchsorted(prefixed, [a, b])
        for i in prefixed[lo:hi].tolist():
            rows[i - a] = prefix[i].replace("%", "%%") + "\n" + rows[i - a]
        text = "\n".join(rows.tolist()) % tuple(values[a:b][written[a:b]].tolist())
        return _without_leading_zeros(text, "E")

    from gcode.parallel import layer_map

    return (list(layer_map(text_of, -(-m // _ROWS_PER_BLOCK), workers)), m + prefix_lines)


def render_gcode(program: MoveProgram, times_s: np.ndarray, header: HeaderInfo,
                 printer: PrinterSettings, gcode: GcodeSettings,
                 toolpaths: ToolpathSettings) -> tuple[str, GcodeStats]:
    """The G-code text and its statistics."""
    pieces, stats = render_gcode_pieces(program, times_s, header, printer, gcode, toolpaths)
    return "\n".join(pieces) + "\n", stats


def render_gcode_pieces(program: MoveProgram, times_s: np.ndarray, header: HeaderInfo,
                        printer: PrinterSettings, gcode: GcodeSettings,
                        toolpaths: ToolpathSettings) -> tuple[list[str], GcodeStats]:
    """The G-code as pieces (lines, and blocks of lines) whose ``"\n".join(pieces) +
    "\n"`` is :func:`render_gcode`'s text, and its statistics: a caller can write
    them one by one (:func:`write_pieces`) instead of making the whole text."""
    stats = program_stats(program, times_s, printer)
    out: list[str] = []
    add = out.append
    mesh_v = header.mesh_volume_mm3
    fil_area = filament_area_mm2(printer)
    model_cm3 = stats.model_filament_mm * fil_area / 1000.0
    d = header.direction
    add(f"; generated by slicerd {__version__} (Marlin flavour)")
    add(f"; model: {safe_text(header.model_name)} ({header.facets} facets, "
        f"{mesh_v / 1000.0:.3f} cm3)")
    add(f"; build direction: ({d[0]:.6f}, {d[1]:.6f}, {d[2]:.6f}) in model coordinates, "
        f"theta1 = {header.theta1_deg:.3f} deg, theta2 = {header.theta2_deg:.3f} deg "
        f"({safe_text(header.method)})")
    add(f"; layer height: {header.layer_height_mm:.3f} mm ({header.plan_kind}, "
        f"{header.layer_count} layers, first layer {header.first_layer_height_mm:.3f} mm)")
    add(f"; objective Y: {header.objective:.6g}")
    # the pipeline measures alongside the G-code, which does not wait for it: the job's
    # report (slicerd slice --json, NAME.json) carries the measured figure
    measured = ("in the job report" if header.volume_error_measured_mm3 is None
                else f"{header.volume_error_measured_mm3:.3f} mm3")
    add(f"; volume error: modelled {header.volume_error_modelled_mm3:.3f} mm3, measured {measured}")
    add(f"; estimated printing time: {format_duration(stats.seconds)} ({stats.seconds:.0f} s)")
    add(f"; filament: {stats.filament_mm:.1f} mm, {stats.filament_cm3:.3f} cm3, "
        f"{stats.filament_g:.2f} g (model alone {model_cm3:.3f} cm3)")
    add(f"; estimated printing time (normal mode) = {format_duration(stats.seconds)}")
    add(f"; filament used [mm] = {stats.filament_mm:.2f}")
    add(f"; filament used [g] = {stats.filament_g:.2f}")
    for line in (header.orientation, header.support, header.bridges, header.adhesion):
        if line:
            add(f"; {safe_text(line)}")
    add(f"; printer: {safe_text(printer.name)}; nozzle {printer.nozzle_diameter_mm:g} mm, filament "
        f"{printer.filament_diameter_mm:g} mm")
    add("")
    if header.thumbnails:       # after the header paragraph, before any command
        out.extend(header.thumbnails)
        add("")

    total_s = max(stats.seconds, ZERO_DURATION_S)
    if gcode.progress:
        add(f"M73 P0 R{int(math.ceil(total_s / 60))}")
    if gcode.write_machine_limits:
        a_xy = max(gcode.max_acceleration_mm_s2, gcode.travel_acceleration_mm_s2)
        add(f"M201 X{a_xy:g} Y{a_xy:g} ; max acceleration mm/s^2")
        add(f"M203 X{gcode.max_feedrate_xy_mm_s:g} Y{gcode.max_feedrate_xy_mm_s:g} "
            f"Z{gcode.max_feedrate_z_mm_s:g} E{gcode.max_feedrate_e_mm_s:g} ; max feedrate mm/s")
        add(f"M204 P{gcode.max_acceleration_mm_s2:g} R{gcode.retract_acceleration_mm_s2:g} "
            f"T{gcode.travel_acceleration_mm_s2:g} ; print, retract, travel acceleration")
        add(f"M205 J{gcode.junction_deviation_mm:g} ; junction deviation mm")
    add("M107 ; fan off")
    print_height = max(program.layer_z_mm) if program.layer_z_mm else 0.0
    values = template_values(printer, gcode, toolpaths, header.layer_height_mm, print_height,
                             len(program.layer_z_mm))
    custom = None
    if gcode.template_language == "prusaslicer":
        custom = _prusaslicer_templates(program, header, printer, gcode)
        start = custom("start_gcode", 0, program.layer_z_mm[0] if program.layer_z_mm else 0.0)
    else:
        start = fill_template(gcode.start_gcode, values)
    if not _has_command(start, "M190"):
        if custom is None:      # (PrusaSlicer's macro language: its M190 alone, as PrusaSlicer)
            add(f"M140 S{gcode.first_layer_bed_temp_c:g}")
        add(f"M190 S{gcode.first_layer_bed_temp_c:g} ; wait for the bed")
    if not _has_command(start, "M109"):
        add(f"M104 S{gcode.first_layer_nozzle_temp_c:g}")
        add(f"M109 S{gcode.first_layer_nozzle_temp_c:g} ; wait for the nozzle")
    if not _has_command(start, "G28"):
        add("G28 ; home all axes")
    add(start)
    add("G90 ; absolute XYZ")
    add("M83 ; relative extrusion" if gcode.relative_e else "M82 ; absolute extrusion")
    add("G92 E0")

    from gcode.parallel import worker_count

    n_head = len(out)
    moves, move_lines = _render_moves(program, times_s, total_s, gcode,
                                      worker_count(toolpaths.workers), custom,
                                      (printer.bed_origin_x_mm, printer.bed_origin_y_mm))
    out.extend(moves)
    if gcode.progress:
        add("M73 P100 R0")
    add(";TYPE:CUSTOM")
    if custom is not None:
        last = len(program.layer_z_mm) - 1
        add(custom("end_gcode", max(last, 0), print_height))
    else:
        add(fill_template(gcode.end_gcode, values))
    add(f"; estimated printing time: {format_duration(stats.seconds)}")
    others = out[:n_head] + out[n_head + len(moves):]      # the header and the end
    lines = move_lines + len(others) + sum(piece.count("\n") for piece in others)
    return out, GcodeStats(stats.seconds, stats.filament_mm, stats.filament_cm3, stats.filament_g,
                           stats.model_filament_mm, lines, stats.support_filament_mm)


def write_pieces(path, pieces: list[str]) -> int:
    """``"\n".join(pieces) + "\n"`` written to ``path`` as ASCII (anything else as
    ``?``), piece by piece (no copy of the whole text is made); returns the bytes
    written. Raises OSError as ``open`` and ``write`` do."""
    with open(path, "w", encoding="ascii", errors="replace", newline="\n") as f:
        for piece in pieces:
            f.write(piece)
            f.write("\n")
    return sum(len(piece) for piece in pieces) + len(pieces)

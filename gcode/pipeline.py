"""One model, all stages: load -> optimize (or fixed) -> place -> plan -> slice
-> supports -> toolpaths -> write, each stage timed, with the measured volume
error computed alongside (a report: the G-code does not wait for it).

:func:`run_pipeline` takes any config object with the attributes ``printer``,
``mesh``, ``objective``, ``optimizer``, ``slicer``, ``support``, ``toolpaths`` and
``gcode`` (``daemon.config.Config`` is one; ``gcode`` never imports the
daemon) and returns a :class:`SliceResult`: plain numbers and strings, all
that the daemon's job record (NAME.json) and ``slicerd slice --json`` print.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from gcode.cooling import slow_down
from gcode.errors import InputError
from gcode.estimate import estimate_times
from gcode.mesh import load_mesh, mesh_from_triangles
from gcode.optimizer import evaluate_fixed, optimize
from gcode.parallel import worker_count
from gcode.progress import ProgressTracker, StageProgress, track, untrack
from gcode.slicer import (measure_volume_error, place_mesh, plan_for, slice_mesh,
                          solid_for_slicing)
from gcode.supports import plan_supports
from gcode.tolerances import MESH_SIZE_REL
from gcode.toolpaths import generate_toolpaths
from gcode.settings import (GcodeSettings, ObjectiveSettings, OptimizerSettings, PrinterSettings,
                            SupportSettings, ToolpathSettings)
from gcode.types import PATH_KINDS, Mesh, Orientation, SlicedModel, SupportPlan, Toolpaths
from gcode.writer import (GcodeStats, HeaderInfo, build_program, filament_area_mm2, program_stats,
                          render_gcode_pieces, write_pieces)


def load_kernels() -> float:
    """Make the optimizer's compiled kernels (:mod:`gcode.kernels`) ready in this
    process, by optimizing a 10 mm cube once; returns the seconds it took.

    numba compiles them on the first run after an install (~25 s, written to
    its cache next to the sources) and loads them from that cache afterwards
    (~0.5 s a process). Call it before timing anything, and in a process that
    forks workers, before forking.
    """
    from gcode import kernels

    start = time.perf_counter()
    kernels.outside_points(np.zeros((3, 1)), np.zeros((1, 4)), MESH_SIZE_REL)  # big meshes
    corners = np.array([[x, y, z] for x in (0, 10) for y in (0, 10) for z in (0, 10)], float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    cube = mesh_from_triangles("kernels.stl", corners[faces])
    optimize(cube, ObjectiveSettings(), OptimizerSettings(iterations=2), PrinterSettings())
    return time.perf_counter() - start


@dataclass(frozen=True)
class SliceResult:
    """What one model's run produced (JSON-able: numbers, strings, tuples, dicts)."""

    model: str
    gcode_path: str
    facets: int
    closed: bool
    mesh_volume_mm3: float
    direction: tuple[float, float, float]
    theta1_deg: float
    theta2_deg: float
    method: str                     # "gso" or "fixed" (--no-optimize)
    layer_height_mm: float
    first_layer_height_mm: float
    plan_kind: str
    layers: int
    height_mm: float
    objective: float
    objective_as_placed: float
    volume_error_modelled_mm3: float
    volume_error_measured_mm3: float | None   # None when not measured
    estimated_time_s: float
    filament_mm: float
    filament_cm3: float
    filament_g: float
    extruded_model_volume_mm3: float    # skirt/brim excluded
    extrusion_ratio: float | None       # extruded model volume / mesh volume (closed meshes)
    infill_percent: float
    gcode_lines: int
    gcode_bytes: int
    paths: dict                     # extrusion kind -> number of paths
    seconds: dict                   # stage -> wall seconds (load, optimize, slice, measure,
                                    # supports, toolpaths, thumbnails, write, total)
    warnings: tuple[str, ...]
    printability: dict = dataclasses.field(default_factory=dict)   # see printability_report
    orientation_terms: dict = dataclasses.field(default_factory=dict)  # see orientation_terms


# The measuring child runs at the lowest priority: it takes a core only where the
# G-code's stages leave one idle (the supports' column pass, the writer's serial part,
# the end), never a share of the toolpath workers' (nice 5 took about a quarter of a
# core from them). The run ends when it is done, so nothing is lost where no core is
# idle: the parent then waits and its core is the child's.
MEASURE_NICENESS = 19


def start_measuring(placed, sliced: SlicedModel, settings, workers: int):
    """The measured volume error (:func:`gcode.slicer.measure_volume_error`) started
    in a forked child (``workers`` as ``toolpaths.workers``; 1 = computed here when
    asked); ``.result()`` gives the mm^3, ``.seconds`` its own wall time."""
    from gcode.parallel import Background

    return Background(lambda: measure_volume_error(placed, sliced, settings.measure_samples,
                                                   settings), worker_count(workers),
                      niceness=MEASURE_NICENESS)


def prepare_pictures(gcode_settings: GcodeSettings, workers: int):
    """The G-code's thumbnails' child, forked now, before the part exists: it imports
    the drawing code (matplotlib, ~0.4 s) while this process reads the model on one
    core, then waits for the placed mesh (``.give(placed)``, once placed) and draws
    it; pass it to :func:`write_gcode`. ``workers`` as ``toolpaths.workers`` (1 =
    drawn in this process when the header asks for them)."""
    from gcode.parallel import Background

    sizes = gcode_settings.thumbnail_sizes
    # matplotlib is imported there, not in this process
    return Background(lambda placed: _thumbnail_lines(placed, sizes), worker_count(workers),
                      prepare=_import_thumbnails if sizes else None, given=True)


def start_pictures(placed, gcode_settings: GcodeSettings, workers: int):
    """:func:`prepare_pictures` given ``placed`` at once. Started as soon as the
    part is placed, it draws while this process plans and slices the layers on
    one core, instead of taking a core from the support workers."""
    pictures = prepare_pictures(gcode_settings, workers)
    pictures.give(placed)
    return pictures


def orientation_terms(orientation: Orientation) -> dict:
    """The objective's terms at the chosen direction and layer height, as the
    optimizer estimated them (``printability`` holds what the G-code then has)."""
    return {
        "objective_form": orientation.objective_form,
        "volume_error_mm3": orientation.volume_error_mm3,
        "ridge_error_mm3": orientation.ridge_error_mm3,
        "layers": orientation.layers,
        "time_estimated_s": orientation.time_s,
        "support_estimated_mm3": orientation.support_mm3,
        "bed_contact_mm2": orientation.bed_contact_mm2,
    }


def orientation_header_line(orientation: Orientation) -> str:
    """One header line with the optimizer's terms (the printable form's; the paper's
    form has only dV and T, which the header gives already)."""
    if orientation.objective_form != "printable":
        return ""
    return (f"orientation terms (objective.form: printable): volume error "
            f"{orientation.volume_error_mm3:.1f} mm3, rounded edges "
            f"{orientation.ridge_error_mm3:.1f} mm3, {orientation.layers:.1f} layers, time "
            f"{orientation.time_s:.0f} s, support region {orientation.support_mm3:.0f} mm3 "
            f"(estimated), flat bed contact {orientation.bed_contact_mm2:.1f} mm2")


def with_infill(settings: ToolpathSettings, infill_percent: float | None) -> ToolpathSettings:
    """``settings`` with ``--infill PERCENT`` applied (checked: 0..100)."""
    if infill_percent is None:
        return settings
    if math.isnan(infill_percent) or not (0.0 <= infill_percent <= 100.0):
        raise InputError(f"--infill {infill_percent:g}: expected a percentage in [0, 100]")
    return dataclasses.replace(settings, infill_percent=float(infill_percent))


def run_pipeline(input_path: str | os.PathLike, config, output_path: str | os.PathLike, *,
                 optimize_direction: bool = True, layer_height_mm: float | None = None,
                 infill_percent: float | None = None, measure: bool = True,
                 on_progress: Callable[[StageProgress], None] | None = None,
                 direction: tuple[float, float, float] | None = None) -> SliceResult:
    """Slice one model to ``output_path``; see the module docstring.

    ``direction`` (model coordinates) fixes the build direction instead of the
    optimizer's (``optimize_direction`` is then ignored), as ``--direction``.

    ``measure=False`` skips the measured volume error: it costs several
    cross-sections per layer. It is not in the G-code's header (the G-code does
    not wait for it); the result carries it, and ``seconds["measure"]`` is its own
    wall time, spent alongside the supports, toolpaths and write stages.

    ``on_progress`` gets the run's progress (:mod:`gcode.progress`): each stage
    as it starts, layers done of layers where the stage knows them, a few
    times a second at most.
    """
    tracker = ProgressTracker(on_progress)
    stage = tracker.stage
    seconds: dict[str, float] = {}
    t_start = time.perf_counter()
    clock = [t_start]

    def lap(name: str) -> None:
        now = time.perf_counter()
        seconds[name] = now - clock[0]
        clock[0] = now

    printer = config.printer
    toolpath_settings = with_infill(config.toolpaths, infill_percent)
    if layer_height_mm is not None:
        if not (printer.min_layer_height_mm <= layer_height_mm <= printer.max_layer_height_mm):
            raise InputError(
                f"--layer-height {layer_height_mm:g}: outside the printer's "
                f"[{printer.min_layer_height_mm:g}, {printer.max_layer_height_mm:g}] mm "
                "(printer.min_layer_height_mm, printer.max_layer_height_mm)")

    # the thumbnails' child imports its drawing code while the model is read here
    pictures = prepare_pictures(config.gcode, toolpath_settings.workers)
    measuring = None
    token = track(tracker)
    try:
        stage("loading")
        mesh = load_mesh(input_path, config.mesh)
        warnings = [f"{mesh.name}: {w}" for w in mesh.warnings]
        lap("load")

        stage("optimizing")
        if direction is not None:
            orientation = evaluate_fixed(mesh, tuple(direction), layer_height_mm,
                                         config.objective, printer)
        elif optimize_direction:
            found = optimize(mesh, config.objective, config.optimizer, printer)
            if layer_height_mm is not None:
                fixed = evaluate_fixed(mesh, found.direction, layer_height_mm, config.objective,
                                       printer)
                found = dataclasses.replace(fixed, method="gso, fixed h", seconds=found.seconds,
                                            evaluations=found.evaluations, history=found.history)
            orientation = found
        else:
            orientation = evaluate_fixed(mesh, (0.0, 0.0, 1.0), layer_height_mm,
                                         config.objective, printer)
        lap("optimize")

        stage("slicing")
        solid = solid_for_slicing(mesh, config.slicer)
        warnings.extend(f"{mesh.name}: {w}" for w in solid.warnings if w not in mesh.warnings)
        placed = place_mesh(solid, orientation.direction, printer)
        pictures.give(placed)
        plan = plan_for(placed, orientation.layer_height_mm, printer, config.slicer)
        sliced = slice_mesh(placed, plan, config.slicer)
        warnings.extend(sliced.warnings)
        lap("slice")

        # the measured volume error is a report, not on the G-code's path: it runs in a
        # child alongside the supports, toolpaths and writer (or, with one worker, after them)
        measuring = (start_measuring(placed, sliced, config.slicer, toolpath_settings.workers)
                     if measure else None)
        out = write_gcode(mesh, orientation, sliced, None, printer, toolpath_settings,
                          config.gcode, output_path, tracker=tracker,
                          support_settings=config.support, pictures=pictures)
    except BaseException:
        pictures.cancel()
        if measuring is not None:
            measuring.cancel()
        raise
    finally:
        untrack(token)
    seconds.update(out.seconds)
    measured = None
    if measuring is not None:
        stage("measuring")
        measured = measuring.result()
    seconds["measure"] = measuring.seconds if measuring is not None else 0.0
    warnings.extend(out.warnings)
    seconds["total"] = time.perf_counter() - t_start
    stats = out.stats
    return SliceResult(
        model=str(input_path), gcode_path=str(output_path), facets=mesh.facet_count,
        closed=mesh.is_closed, mesh_volume_mm3=mesh.volume_mm3,
        direction=tuple(orientation.direction), theta1_deg=math.degrees(orientation.theta1_rad),
        theta2_deg=math.degrees(orientation.theta2_rad), method=orientation.method,
        layer_height_mm=orientation.layer_height_mm, first_layer_height_mm=out.first_layer_height_mm,
        plan_kind=sliced.plan.kind, layers=len(sliced.plan), height_mm=sliced.placed.height_mm,
        objective=orientation.objective, objective_as_placed=orientation.objective_as_placed,
        volume_error_modelled_mm3=orientation.volume_error_mm3,
        volume_error_measured_mm3=measured, estimated_time_s=stats.seconds,
        filament_mm=stats.filament_mm, filament_cm3=stats.filament_cm3,
        filament_g=stats.filament_g, extruded_model_volume_mm3=out.model_volume_mm3,
        extrusion_ratio=out.extrusion_ratio,
        infill_percent=toolpath_settings.infill_percent, gcode_lines=stats.lines,
        gcode_bytes=out.bytes, paths=out.paths, seconds=seconds, warnings=tuple(warnings),
        printability=out.printability, orientation_terms=orientation_terms(orientation))


@dataclass(frozen=True)
class GcodeOutcome:
    """The toolpaths and write stages' results for one sliced model."""

    path: str
    stats: GcodeStats
    bytes: int
    paths: dict                     # extrusion kind -> number of paths
    model_volume_mm3: float         # extruded, skirt/brim excluded
    extrusion_ratio: float | None   # model_volume / mesh volume, closed meshes only
    first_layer_height_mm: float
    seconds: dict                   # supports, toolpaths, thumbnails, write
    warnings: tuple[str, ...]
    printability: dict = dataclasses.field(default_factory=dict)   # see printability_report


def printability_report(plan: SupportPlan, toolpaths: Toolpaths, support_filament_mm: float,
                        printer: PrinterSettings) -> dict:
    """What the supports, bridges and adhesion did, as plain numbers (JSON, header, job record).

    ``support_volume_mm3`` is the filament fed on support and interface paths
    times the filament's cross-section (what the G-code extrudes).
    """
    return {
        "support_enabled": plan.enabled,
        "support_volume_mm3": support_filament_mm * filament_area_mm2(printer),
        "support_layers": plan.support_layers,
        "overhang_mm2": plan.overhang_mm2,
        "unsupported_overhang_mm2": plan.unsupported_mm2,
        "bridges": plan.bridge_count,
        "bridge_area_mm2": plan.bridge_area_mm2,
        "first_layer_contact_mm2": toolpaths.contact_mm2,
        "adhesion": toolpaths.adhesion,
        "brim": toolpaths.adhesion == "brim",
        "adhesion_reason": toolpaths.adhesion_reason,
    }


def _header_lines(report: dict, support: SupportSettings, toolpaths: ToolpathSettings):
    """(support, bridges, adhesion) header lines; a feature switched off writes none."""
    sup = (f"support: {report['support_volume_mm3']:.1f} mm3 in {report['support_layers']} "
           f"layers (support.enabled: {support.enabled}), overhang "
           f"{report['overhang_mm2']:.1f} mm2 summed over layers, unsupported "
           f"{report['unsupported_overhang_mm2']:.1f} mm2") if support.enabled != "off" else ""
    bridges = (f"bridges: {report['bridges']}, {report['bridge_area_mm2']:.1f} mm2"
               if support.bridges else "")
    adhesion = (f"first-layer contact: {report['first_layer_contact_mm2']:.1f} mm2; adhesion: "
                f"{report['adhesion']} ({report['adhesion_reason']})"
                if toolpaths.adhesion == "auto" else "")
    return sup, bridges, adhesion


def write_gcode(mesh: Mesh, orientation: Orientation, sliced: SlicedModel,
                measured_volume_error_mm3: float | None, printer: PrinterSettings,
                toolpath_settings: ToolpathSettings, gcode_settings: GcodeSettings,
                output_path: str | os.PathLike,
                tracker: ProgressTracker | None = None,
                support_settings: SupportSettings = SupportSettings(),
                pictures=None) -> GcodeOutcome:
    """Supports -> toolpaths -> moves -> time estimate -> G-code file, for a sliced model.

    ``pictures``: the thumbnails already started (:func:`start_pictures` on
    ``sliced.placed``); None starts them here, alongside the supports and toolpaths.
    ``tracker``: the run's progress (:class:`gcode.progress.ProgressTracker`)."""
    tracker = tracker or ProgressTracker(None)
    stage = tracker.stage
    seconds: dict[str, float] = {}
    workers = worker_count(toolpath_settings.workers)
    if pictures is None:
        pictures = start_pictures(sliced.placed, gcode_settings, workers)
    token = track(tracker)
    try:
        return _write_gcode(mesh, orientation, sliced, measured_volume_error_mm3, printer,
                            toolpath_settings, gcode_settings, output_path, stage,
                            support_settings, workers, pictures, seconds)
    except BaseException:
        pictures.cancel()
        raise
    finally:
        untrack(token)


def _import_thumbnails() -> None:
    import gcode.thumbnails  # noqa: F401  (matplotlib: not for every CLI command)


def _thumbnail_lines(placed, sizes) -> list[str]:
    from gcode.thumbnails import thumbnail_lines   # matplotlib: not for every CLI command

    return thumbnail_lines(placed, sizes) if sizes else []


def _write_gcode(mesh, orientation, sliced, measured_volume_error_mm3, printer,
                 toolpath_settings, gcode_settings, output_path, stage, support_settings,
                 workers, pictures, seconds) -> GcodeOutcome:
    t_sup = time.perf_counter()
    stage("supports")
    support_plan = plan_supports(sliced, support_settings, name=mesh.name, workers=workers)
    t0 = time.perf_counter()
    seconds["supports"] = t0 - t_sup
    stage("toolpaths")
    toolpaths = generate_toolpaths(sliced, toolpath_settings, printer, name=mesh.name,
                                   supports=support_plan)
    t1 = time.perf_counter()
    seconds["toolpaths"] = t1 - t0
    stage("writing")
    program = slow_down(build_program(toolpaths, toolpath_settings, printer), gcode_settings)
    times = estimate_times(program, gcode_settings)
    support_filament = program_stats(program, times, printer).support_filament_mm
    report = printability_report(support_plan, toolpaths, support_filament, printer)
    sup_line, bridge_line, adhesion_line = _header_lines(report, support_settings,
                                                         toolpath_settings)
    plan = sliced.plan
    first_h = plan.layers[0][1] - plan.layers[0][0] if plan.layers else 0.0
    t_pictures = time.perf_counter()
    thumbnails = pictures.result()
    waited = time.perf_counter() - t_pictures
    seconds["thumbnails"] = pictures.seconds          # its own time, here or in the child
    header = HeaderInfo(
        model_name=mesh.name, facets=mesh.facet_count, direction=orientation.direction,
        theta1_deg=math.degrees(orientation.theta1_rad),
        theta2_deg=math.degrees(orientation.theta2_rad),
        layer_height_mm=orientation.layer_height_mm, first_layer_height_mm=first_h,
        layer_count=len(plan), plan_kind=plan.kind, objective=orientation.objective,
        volume_error_modelled_mm3=orientation.volume_error_mm3,
        volume_error_measured_mm3=measured_volume_error_mm3, mesh_volume_mm3=mesh.volume_mm3,
        method=orientation.method, orientation=orientation_header_line(orientation),
        support=sup_line, bridges=bridge_line, adhesion=adhesion_line,
        thumbnails=tuple(thumbnails))
    pieces, stats = render_gcode_pieces(program, times, header, printer, gcode_settings,
                                        toolpath_settings)
    output_path = Path(output_path)
    try:
        size = write_pieces(output_path, pieces)
    except OSError as exc:
        raise InputError(f"{output_path}: cannot write G-code: {exc.strerror or exc}") from None
    seconds["write"] = time.perf_counter() - t1 - waited
    model_volume = stats.model_filament_mm * filament_area_mm2(printer)
    counts = {kind: 0 for kind in PATH_KINDS}
    for layer in toolpaths.layers:
        for path in layer.paths:
            counts[path.kind] += 1
    warnings = list(support_plan.warnings) + list(toolpaths.warnings)
    part_volume = mesh.volume_mm3 if mesh.is_closed and mesh.volume_mm3 > 0 else model_volume
    much = support_settings.much_support_percent
    if part_volume > 0 and report["support_volume_mm3"] > much / 100.0 * part_volume:
        warnings.append(f"{mesh.name}: needs much support: {report['support_volume_mm3']:.0f} mm^3, "
                        f"{100 * report['support_volume_mm3'] / part_volume:.0f} % of the part's "
                        f"{part_volume:.0f} mm^3 (over support.much_support_percent {much:g}); "
                        "another build direction may need less")
    return GcodeOutcome(
        path=str(output_path), stats=stats, bytes=size,
        paths={k: v for k, v in counts.items() if v}, model_volume_mm3=model_volume,
        extrusion_ratio=(model_volume / mesh.volume_mm3
                         if mesh.is_closed and mesh.volume_mm3 > 0 else None),
        first_layer_height_mm=first_h, seconds=seconds, warnings=tuple(warnings),
        printability=report)

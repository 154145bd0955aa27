"""``slicerd slice MODEL``: orient, place, plan and slice one model.

Prints the build direction, the layer plan and both volume errors (the
paper's modelled dV, eq. 8, and the measured one between the layer stack and
the mesh); ``--export-svg OUT.svg`` writes every layer's contours.

The work is split so more outputs can be added: :func:`add_arguments` declares
the options, :func:`slice_from_args` does the slicing and returns a
:class:`SliceRun`, :func:`export` writes the requested files, :func:`report`
prints. A new output (``-o OUT.gcode``) adds an argument and a step in
:func:`export`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from daemon.cli import config_from_args, load_kernels_telling, numbers
from daemon.cli.stages import add_quiet, stage_display
from daemon.config import Config
from gcode.errors import InputError
from gcode.mesh import load_mesh
from gcode.progress import ProgressTracker
from gcode.slicer import place_mesh, plan_for, slice_mesh, solid_for_slicing
from gcode.types import Mesh, Orientation, PlacedMesh, LayerPlan, SlicedModel


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "slice", parents=[common], help="slice a model to layer contours",
        description="Orient a model (GSO, or a given direction), place it on the bed, plan its "
                    "layers and cut every layer into contours; report the modelled and the "
                    "measured volume error.")
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p) -> None:
    p.add_argument("model", help="STL/OBJ/PLY/3MF file")
    p.add_argument("-o", "--output", metavar="OUT.gcode",
                   help="write Marlin G-code (walls, skins, infill, skirt; see the toolpaths "
                        "and gcode profile sections)")
    p.add_argument("--infill", metavar="PERCENT", type=float,
                   help="sparse infill density for -o (default: toolpaths.infill_percent); "
                        "100 = solid")
    p.add_argument("--export-svg", metavar="OUT.svg",
                   help="write every layer's contours as SVG (bed coordinates, mm)")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--direction", metavar="X,Y,Z", type=numbers,
                     help="build direction in model coordinates instead of optimising it; "
                          "a negative first component works as printed (--direction "
                          "-0.08,0.97,-0.24), and so does --direction=-0.08,0.97,-0.24")
    how.add_argument("--no-optimize", action="store_true",
                     help="slice the model as it stands (direction +Z)")
    p.add_argument("--layer-height", metavar="MM", type=float,
                   help="layer height (default: the optimiser's, or the best for the direction)")
    p.add_argument("--adaptive", action="store_true",
                   help="adaptive layer plan (the paper's AAD; same as --set slicer.adaptive=true)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_quiet(p)


@dataclass(frozen=True)
class SliceRun:
    config: Config
    mesh: Mesh
    orientation: Orientation
    placed: PlacedMesh
    plan: LayerPlan
    sliced: SlicedModel
    measured_volume_error_mm3: float | None   # None until measuring.result()
    seconds: dict
    measuring: object = None        # gcode.parallel.Background: the measured volume error
    pictures: object = None         # gcode.parallel.Background: the G-code's thumbnails (-o)
    outputs: dict = dataclasses.field(default_factory=dict)  # summaries export() adds


def parse_direction(text: str) -> tuple[float, float, float]:
    parts = text.replace(" ", "").split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise InputError(f"--direction {text!r}: expected three numbers X,Y,Z, e.g. 0,0,1")
    if math.hypot(*values) < 1e-12:
        raise InputError(f"--direction {text!r}: the zero vector is not a direction")
    norm = math.hypot(*values)
    return (values[0] / norm, values[1] / norm, values[2] / norm)


def _orient(mesh: Mesh, config: Config, direction, layer_height_mm) -> Orientation:
    from gcode.optimizer import evaluate_fixed, optimize   # the optimizer stage, lazily

    if direction is None:
        found = optimize(mesh, config.objective, config.optimizer, config.printer)
        if layer_height_mm is None:
            return found
        direction = found.direction
    return evaluate_fixed(mesh, direction, layer_height_mm, config.objective, config.printer)


def slice_from_args(args, tracker: ProgressTracker | None = None) -> SliceRun:
    """Load, orient, place, plan and slice; ``tracker`` is told each stage."""
    tracker = tracker or ProgressTracker(None)
    config = config_from_args(args)
    if getattr(args, "infill", None) is not None and not getattr(args, "output", None):
        raise InputError("--infill applies to the G-code: add -o OUT.gcode")
    if getattr(args, "adaptive", False):
        config = dataclasses.replace(config, slicer=dataclasses.replace(config.slicer,
                                                                         adaptive=True))
    printer = config.printer
    h = args.layer_height
    if h is not None and not (printer.min_layer_height_mm <= h <= printer.max_layer_height_mm):
        raise InputError(f"--layer-height {h:g}: outside the printer's "
                         f"[{printer.min_layer_height_mm:g}, {printer.max_layer_height_mm:g}] mm "
                         "(printer.min_layer_height_mm, printer.max_layer_height_mm)")
    direction = None
    if args.direction is not None:
        direction = parse_direction(args.direction)
    elif args.no_optimize:
        direction = (0.0, 0.0, 1.0)
    seconds = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = now - clock
        clock = now

    from gcode.pipeline import prepare_pictures, start_measuring

    # the thumbnails need only the placed part: their child imports its drawing code
    # while the model is read here and draws while the layers are sliced (one core is
    # idle then)
    pictures = (prepare_pictures(config.gcode, config.toolpaths.workers)
                if getattr(args, "output", None) else None)
    try:
        tracker.stage("loading")
        mesh = load_mesh(Path(args.model), config.mesh)
        lap("load")
        tracker.stage("optimizing")
        orientation = _orient(mesh, config, direction, h)
        lap("orient")
        tracker.stage("slicing")
        placed = place_mesh(solid_for_slicing(mesh, config.slicer), orientation.direction,
                            printer)
        if pictures is not None:
            pictures.give(placed)
        plan = plan_for(placed, orientation.layer_height_mm, printer, config.slicer)
        lap("plan")
        sliced = slice_mesh(placed, plan, config.slicer)
        lap("slice")
    except BaseException:
        if pictures is not None:
            pictures.cancel()
        raise
    # alongside the G-code (which does not wait for it): see run()
    measuring = start_measuring(placed, sliced, config.slicer, config.toolpaths.workers)
    return SliceRun(config=config, mesh=mesh, orientation=orientation, placed=placed, plan=plan,
                    sliced=sliced, measured_volume_error_mm3=None, seconds=seconds,
                    measuring=measuring, pictures=pictures)


def export(args, result: SliceRun, tracker: ProgressTracker | None = None) -> dict:
    """Write the files the options ask for; returns {kind: path}. ``tracker``:
    the run's progress (the G-code's stages)."""
    written = {}
    if getattr(args, "output", None):
        from gcode.pipeline import with_infill, write_gcode

        config = result.config
        out = write_gcode(result.mesh, result.orientation, result.sliced,
                          result.measured_volume_error_mm3, config.printer,
                          with_infill(config.toolpaths, args.infill), config.gcode, args.output,
                          tracker=tracker, support_settings=config.support,
                          pictures=result.pictures)
        result.seconds.update(out.seconds)
        written["gcode"] = out.path
        result.outputs["gcode"] = {
            "path": out.path, "lines": out.stats.lines, "bytes": out.bytes,
            "estimated_time_s": out.stats.seconds, "filament_mm": out.stats.filament_mm,
            "filament_cm3": out.stats.filament_cm3, "filament_g": out.stats.filament_g,
            "extruded_model_volume_mm3": out.model_volume_mm3,
            "extrusion_ratio": out.extrusion_ratio, "paths": out.paths,
            "printability": out.printability, "warnings": list(out.warnings)}
    if args.export_svg:
        from gcode.svg_export import write_svg

        printer = result.config.printer
        written["svg"] = str(write_svg(result.sliced, args.export_svg,
                                       (printer.bed_x_mm, printer.bed_y_mm)))
    return written


def record(result: SliceRun, written: dict) -> dict:
    from gcode.pipeline import orientation_terms

    o, plan = result.orientation, result.plan
    heights = [top - bottom for bottom, top in plan.layers]
    return {
        "model": result.mesh.name,
        "facets": result.mesh.facet_count,
        "direction": list(o.direction),
        "method": o.method,
        "layer_height_mm": o.layer_height_mm,
        "plan": plan.kind,
        "layers": len(plan),
        "min_layer_height_mm": min(heights) if heights else 0.0,
        "max_layer_height_mm": max(heights) if heights else 0.0,
        "height_mm": result.placed.height_mm,
        "volume_error_modelled_mm3": o.volume_error_mm3,
        "volume_error_measured_mm3": result.measured_volume_error_mm3,
        "mesh_volume_mm3": result.mesh.volume_mm3,
        "objective": o.objective,
        "orientation_terms": orientation_terms(o),
        "seconds": result.seconds,
        "outputs": written,
        **({"estimated_time_s": result.outputs["gcode"]["estimated_time_s"],
            "filament_mm": result.outputs["gcode"]["filament_mm"],
            "filament_g": result.outputs["gcode"]["filament_g"],
            "printability": result.outputs["gcode"]["printability"],
            "gcode": result.outputs["gcode"]} if "gcode" in result.outputs else {}),
        "warnings": [f"{result.mesh.name}: {w}" for w in result.mesh.warnings]
                    + [f"{result.mesh.name}: {w}" for w in result.placed.mesh.warnings
                       if w not in result.mesh.warnings]
                    + list(result.sliced.warnings)
                    + list(result.outputs.get("gcode", {}).get("warnings", [])),
    }


def report(rec: dict) -> None:
    x, y, z = rec["direction"]
    print(f"model            {rec['model']} ({rec['facets']} facets)")
    print(f"build direction  ({x:+.5f}, {y:+.5f}, {z:+.5f})  [{rec['method']}]")
    if rec["plan"] == "uniform":
        plan = f"{rec['layer_height_mm']:.3f} mm"
    else:
        plan = f"{rec['min_layer_height_mm']:.3f}-{rec['max_layer_height_mm']:.3f} mm"
    print(f"layers           {rec['layers']} {rec['plan']}, {plan} (height {rec['height_mm']:.2f} mm)")
    print(f"volume error     modelled {rec['volume_error_modelled_mm3']:.1f} mm^3 (eq. 8, "
          f"h = {rec['layer_height_mm']:.3f} mm), measured {rec['volume_error_measured_mm3']:.1f} "
          f"mm^3 (layer stack vs mesh)")
    t = rec["seconds"]
    print(f"time             slice {t['slice'] * 1000:.0f} ms, measure {t['measure'] * 1000:.0f} ms, "
          f"orient {t['orient'] * 1000:.0f} ms")
    if "gcode" in rec:
        g = rec["gcode"]
        ratio = ("" if g["extrusion_ratio"] is None
                 else f", extruded {100 * g['extrusion_ratio']:.2f} % of the mesh volume")
        print(f"g-code           {g['lines']} lines, estimated {g['estimated_time_s'] / 60:.1f} min, "
              f"filament {g['filament_mm'] / 1000:.2f} m / {g['filament_g']:.1f} g{ratio}")
        p = g["printability"]
        print(f"support          {p['support_volume_mm3']:.0f} mm^3 in {p['support_layers']} layers "
              f"({p['support_enabled']}); bridges {p['bridges']}, {p['bridge_area_mm2']:.0f} mm^2")
        print(f"adhesion         {p['adhesion']}: {p['adhesion_reason']}")
        print(f"time             supports {t['supports'] * 1000:.0f} ms, "
              f"toolpaths {t['toolpaths'] * 1000:.0f} ms, write "
              f"{t['write'] * 1000:.0f} ms, total {t['total'] * 1000:.0f} ms")
    for kind, path in rec["outputs"].items():
        print(f"wrote            {path} ({kind})")


def run(args) -> int:
    start = time.perf_counter()
    if args.direction is None and not args.no_optimize:
        load_kernels_telling()      # the optimizer's compiled code, loaded before the stages are timed
    display = stage_display(args)
    tracker = ProgressTracker(display)
    try:
        result = slice_from_args(args, tracker)
        try:
            written = export(args, result, tracker)
        except BaseException:
            result.measuring.cancel()
            raise
        tracker.stage("measuring")
        measured = result.measuring.result()
    finally:
        if display is not None:
            display.close()
    result = dataclasses.replace(result, measured_volume_error_mm3=measured)
    result.seconds["measure"] = result.measuring.seconds
    result.seconds["optimize"] = result.seconds.get("orient", 0.0)
    result.seconds["total"] = time.perf_counter() - start
    rec = record(result, written)
    if args.json:
        print(json.dumps(rec))
    else:
        for warning in rec["warnings"]:
            print(f"slicerd: warning: {warning}", file=sys.stderr)
        report(rec)
    return 0

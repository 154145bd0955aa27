"""``slicerd optimize MODEL``: the build direction and layer height that minimise Y."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from daemon.cli import config_from_args, load_kernels_telling
from daemon.cli.stages import add_quiet, stage_display
from gcode import SAMPLE_MODEL
from gcode.mesh import load_mesh
from gcode.optimizer import optimize
from gcode.progress import STAGE_SHARE, ProgressTracker
from gcode.types import Orientation


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "optimize", parents=[common],
        help="choose build direction and layer height (GSO)",
        description="Choose the build direction and layer height that minimise the paper's "
                    "objective Y = k1*dV + k2*T, by group search optimization.")
    p.add_argument("model", nargs="?", help="STL/OBJ/PLY/3MF file (default: the bundled sample)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_quiet(p)
    p.set_defaults(func=run)


def orientation_record(model: str, facets: int, o: Orientation) -> dict:
    return {
        "model": model,
        "facets": facets,
        "direction": list(o.direction),
        "theta1_deg": math.degrees(o.theta1_rad),
        "theta2_deg": math.degrees(o.theta2_rad),
        "layer_height_mm": o.layer_height_mm,
        "volume_error_mm3": o.volume_error_mm3,
        "layers": o.layers,
        "height_mm": o.height_mm,
        "objective": o.objective,
        "objective_as_placed": o.objective_as_placed,
        "objective_form": o.objective_form,
        "ridge_error_mm3": o.ridge_error_mm3,
        "time_s": o.time_s,
        "support_mm3": o.support_mm3,
        "bed_contact_mm2": o.bed_contact_mm2,
        "warnings": list(o.warnings),
        "evaluations": o.evaluations,
        "seconds": o.seconds,
    }


def run(args) -> int:
    config = config_from_args(args)
    path = Path(args.model) if args.model else SAMPLE_MODEL
    display = stage_display(args)
    stages = ("loading", "optimizing")
    tracker = ProgressTracker(display, stages=stages,
                              shares={s: STAGE_SHARE[s] for s in stages})
    try:
        tracker.stage("loading")
        mesh = load_mesh(path, config.mesh)
        load_kernels_telling()      # compiled code: like the model, not the optimizer's time
        tracker.stage("optimizing")
        o = optimize(mesh, config.objective, config.optimizer, config.printer)
    finally:
        if display is not None:
            display.close()
    for warning in mesh.warnings:
        print(f"slicerd: warning: {mesh.name}: {warning}", file=sys.stderr)
    record = orientation_record(str(path), mesh.facet_count, o)
    for warning in o.warnings:
        print(f"slicerd: warning: {mesh.name}: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(record))
        return 0
    x, y, z = o.direction
    print(f"model            {path} ({mesh.facet_count} facets)")
    print(f"build direction  ({x:+.5f}, {y:+.5f}, {z:+.5f})  "
          f"theta1 {record['theta1_deg']:.2f} deg, theta2 {record['theta2_deg']:.2f} deg")
    print(f"layer height     {o.layer_height_mm:.4f} mm")
    print(f"volume error     {o.volume_error_mm3:.2f} mm^3 (modelled, eq. 8)")
    print(f"layers           {o.layers:.1f} (height {o.height_mm:.2f} mm)")
    if o.objective_form == "printable":
        print(f"surface error    {o.ridge_error_mm3:.2f} mm^3 more from the rounded edges")
        print(f"print time       {o.time_s / 3600:.2f} h (estimate, part and support)")
    print(f"support          {o.support_mm3:,.0f} mm^3 under overhangs (estimate)")
    print(f"bed contact      {o.bed_contact_mm2:,.1f} mm^2 of flat face")
    unit = " s" if o.objective_form == "printable" else ""
    print(f"objective Y      {o.objective:.3f}{unit}   (as placed, +Z: {o.objective_as_placed:.3f})"
          f"  [{o.objective_form}]")
    print(f"search           {o.evaluations} evaluations in {o.seconds * 1000:.1f} ms")
    return 0

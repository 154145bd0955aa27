"""Contours for a model at a uniform layer height: slicerd's slicer against
trimesh's ``section_multiplane`` + ``polygons_full`` (the anchor), same cut
heights, same run.

    python benchmarks/bench_slicer.py [--model tests/models/bunny.stl] [--layer-height 0.2]

Both sides start from the loaded mesh in memory and do all their own work
(slicerd: edge table, crossings, chaining, nesting, shapely MultiPolygons;
trimesh: a fresh ``Trimesh`` per run so its caches are rebuilt, sections,
closed polygons with holes). Best of ``--repeat`` runs each. The per-layer
areas of the two are compared where both closed every loop.

    python benchmarks/bench_slicer.py --measure-study [--models bunny fandisk rocker-arm teapot]

``--measure-study``: the measured volume error's quadrature against the converged
figure, each model upright at ``--layer-height`` as ``slicerd slice --no-optimize``
slices it (hole caps included): the old rule (midpoints of equal sub-intervals,
computed here from the same sections and overlays) at 4 and 32 heights a layer
(32: the reference), and ``gcode.slicer.measure_volume_error``'s Gauss-Radau
heights at 2, 4 and 8, each with its deviation from the reference and its CPU
seconds (``time.process_time``), with the load average.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcode.mesh import load_mesh  # noqa: E402
from gcode.settings import PrinterSettings, SlicerSettings  # noqa: E402
from gcode.slicer import (adaptive_plan, measure_volume_error, place_mesh,  # noqa: E402
                          slice_mesh, uniform_plan)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(ROOT / "tests" / "models" / "bunny.stl"))
    parser.add_argument("--layer-height", type=float, default=0.2)
    parser.add_argument("--repeat", type=int, default=7, help="runs of slicerd (best is kept)")
    parser.add_argument("--anchor-repeat", type=int, default=2, help="runs of trimesh")
    parser.add_argument("--extras", action="store_true",
                        help="also time the measured volume error and the adaptive plan")
    parser.add_argument("--measure-study", action="store_true",
                        help="the measured volume error's quadrature against the converged figure")
    parser.add_argument("--models", nargs="+", default=["bunny", "fandisk", "rocker-arm", "teapot"])
    args = parser.parse_args()
    if args.measure_study:
        return measure_study(args.models, args.layer_height)

    import trimesh

    printer = PrinterSettings()
    settings = SlicerSettings()
    mesh = load_mesh(args.model)
    placed = place_mesh(mesh, (0.0, 0.0, 1.0), printer)
    plan = uniform_plan(placed.height_mm, args.layer_height, args.layer_height)
    cuts = np.array([(b + t) / 2 for b, t in plan.layers])
    print(f"model {Path(args.model).name}: {mesh.facet_count} facets, height "
          f"{placed.height_mm:.2f} mm, {len(plan)} layers at {args.layer_height} mm")

    slice_mesh(placed, plan, settings)          # warm-up (imports, allocator)
    ours = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        sliced = slice_mesh(placed, plan, settings)
        ours.append(time.perf_counter() - t0)

    theirs = []
    for _ in range(args.anchor_repeat):
        tm = trimesh.Trimesh(placed.vertices.copy(), mesh.faces.copy(), process=False)
        t0 = time.perf_counter()
        sections = tm.section_multiplane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], cuts)
        polygons = [s.polygons_full if s is not None else [] for s in sections]
        theirs.append(time.perf_counter() - t0)

    worst, compared = 0.0, 0
    for layer, section, polys in zip(sliced.layers, sections, polygons):
        if section is None or len(section.dangling) or layer.open_chains_closed \
                or layer.open_chains_dropped:
            continue
        a, b = layer.region.area, sum(p.area for p in polys)
        worst = max(worst, abs(a - b) / max(b, 1e-12))
        compared += 1

    best, anchor = min(ours), min(theirs)
    print(f"slicerd slice_mesh           best {best:.4f} s  median {statistics.median(ours):.4f} s "
          f"({args.repeat} runs)")
    print(f"trimesh section_multiplane + polygons_full (anchor)  best {anchor:.4f} s "
          f"({args.anchor_repeat} runs)")
    print(f"ratio anchor / slicerd       {anchor / best:.1f}x")
    print(f"per-layer area agreement     max rel. difference {worst:.1e} over {compared} layers "
          f"closed in both")
    for w in sliced.warnings:
        print(f"  warning: {w}")

    if args.extras:
        t0 = time.perf_counter()
        measured = measure_volume_error(placed, sliced, settings.measure_samples, settings)
        t1 = time.perf_counter()
        adaptive = adaptive_plan(placed, printer, settings)
        t2 = time.perf_counter()
        print(f"measured volume error        {measured:.1f} mm^3 "
              f"({settings.measure_samples} samples/layer) in {t1 - t0:.3f} s")
        print(f"adaptive plan (AAD)          {len(adaptive)} layers in {t2 - t1:.3f} s")
    return 0


def midpoint_volume_error(placed, sliced, samples: int, settings: SlicerSettings) -> float:
    """The measured volume error with the old rule: ``samples`` midpoints of equal
    sub-intervals a layer, each weighing h / samples; the same sections and overlays."""
    from gcode.slicer import _sections, mesh_edges, symmetric_difference_areas

    frac = (np.arange(samples) + 0.5) / samples
    z, w, printed = [], [], []
    for layer in sliced.layers:
        h = layer.z_top_mm - layer.z_bottom_mm
        z.append(layer.z_bottom_mm + frac * h)
        w.append(np.full(samples, h / samples))
        printed += [layer.region] * samples
    top = sliced.layers[-1].z_top_mm
    if placed.height_mm - top > 1e-9:
        gap = placed.height_mm - top
        z.append(top + frac * gap)
        w.append(np.full(samples, gap / samples))
        printed += [shapely.MultiPolygon()] * samples
    z, w, printed = np.concatenate(z), np.concatenate(w), np.array(printed, dtype=object)
    topology = mesh_edges(placed.mesh.faces)
    total = 0.0
    for lo in range(0, len(z), 256):
        truth = _sections(placed, z[lo:lo + 256], settings, topology).regions
        total += float((symmetric_difference_areas(printed[lo:lo + 256], truth)
                        * w[lo:lo + 256]).sum())
    return total


def measure_study(models: list[str], layer_height_mm: float) -> int:
    from gcode.slicer import plan_for, solid_for_slicing

    printer, settings = PrinterSettings(), SlicerSettings()
    print(f"load {os.getloadavg()[0]:.2f}; layer height {layer_height_mm} mm, upright")
    for name in models:
        mesh = load_mesh(ROOT / "tests" / "models" / f"{name}.stl")
        placed = place_mesh(solid_for_slicing(mesh, settings), (0.0, 0.0, 1.0), printer)
        sliced = slice_mesh(placed, plan_for(placed, layer_height_mm, printer, settings),
                            settings)
        rows = []
        for rule, samples in (("midpoints", 32), ("midpoints", 4), ("radau", 2), ("radau", 4),
                              ("radau", 8)):
            t0 = time.process_time()
            value = (midpoint_volume_error(placed, sliced, samples, settings)
                     if rule == "midpoints" else
                     measure_volume_error(placed, sliced, samples, settings))
            rows.append((rule, samples, value, time.process_time() - t0))
        reference = rows[0][2]
        print(f"{name:11s} reference (32 midpoints) {reference:.3f} mm^3 "
              f"({rows[0][3]:.2f} s CPU)")
        for rule, samples, value, cpu in rows[1:]:
            print(f"  {rule:9s} x{samples:<2d} {value:10.3f} mm^3 "
                  f"{100 * (value - reference) / reference:+7.3f} %  {cpu:.2f} s CPU")
    print(f"load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

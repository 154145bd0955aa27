"""Contours for a model at a uniform layer height: slicerd's slicer against
trimesh's ``section_multiplane`` + ``polygons_full`` (the anchor), same cut
heights, same run.

    python benchmarks/bench_slicer.py [--model ../shared/models/bunny.stl] [--layer-height 0.2]

Both sides start from the loaded mesh in memory and do all their own work
(slicerd: edge table, crossings, chaining, nesting, shapely MultiPolygons;
trimesh: a fresh ``Trimesh`` per run so its caches are rebuilt, sections,
closed polygons with holes). Best of ``--repeat`` runs each. The per-layer
areas of the two are compared where both closed every loop.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gcode.mesh import load_mesh  # noqa: E402
from gcode.settings import PrinterSettings, SlicerSettings  # noqa: E402
from gcode.slicer import (adaptive_plan, measure_volume_error, place_mesh,  # noqa: E402
                          slice_mesh, uniform_plan)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(ROOT.parent / "shared" / "models" / "bunny.stl"))
    parser.add_argument("--layer-height", type=float, default=0.2)
    parser.add_argument("--repeat", type=int, default=7, help="runs of slicerd (best is kept)")
    parser.add_argument("--anchor-repeat", type=int, default=2, help="runs of trimesh")
    parser.add_argument("--extras", action="store_true",
                        help="also time the measured volume error and the adaptive plan")
    args = parser.parse_args()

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


if __name__ == "__main__":
    sys.exit(main())

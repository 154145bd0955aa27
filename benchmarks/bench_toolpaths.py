"""CPU seconds of the toolpath stage alone (one core), per model.

    python benchmarks/bench_toolpaths.py [--models bunny fandisk rocker-arm]
                                         [--layer-height 0.2] [--runs 1] [--profile N]
                                         [--tree /work/main]

Each model is loaded, sliced with its build direction as it stands (as
``slicerd slice MODEL --no-optimize --layer-height 0.2``, default profile,
supports as configured) and its support plan made, outside the clock; then
``gcode.toolpaths.generate_toolpaths`` runs ``--runs`` times and the least
process CPU time (``time.process_time``, all threads of this process) and wall
time are printed with the load average (``os.getloadavg()``) of the moment.
Target (issue 17): <= 3 s CPU on the bunny at 0.2 mm. ``--profile N`` prints
cProfile's N most expensive functions (by own time) of the last run instead of
nothing. ``--tree DIR`` imports slicerd from another checkout (DIR) instead of
this one, for a before/after figure on the same machine.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
MODELS = REPO.parent / "shared" / "models"


def prepared(model: str, layer_height_mm: float):
    """(sliced model, support plan, config) for ``model``, build direction +Z."""
    from daemon.config import load_config
    from gcode.mesh import load_mesh
    from gcode.optimizer import evaluate_fixed
    from gcode.slicer import place_mesh, plan_for, slice_mesh, solid_for_slicing
    from gcode.supports import plan_supports

    config = load_config()
    mesh = load_mesh(MODELS / f"{model}.stl", config.mesh)
    orientation = evaluate_fixed(mesh, (0.0, 0.0, 1.0), layer_height_mm, config.objective,
                                 config.printer)
    placed = place_mesh(solid_for_slicing(mesh, config.slicer), orientation.direction,
                        config.printer)
    sliced = slice_mesh(placed, plan_for(placed, orientation.layer_height_mm, config.printer,
                                         config.slicer), config.slicer)
    plan = plan_supports(sliced, config.support, name=mesh.name)
    return sliced, plan, config


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["bunny"])
    ap.add_argument("--layer-height", type=float, default=0.2)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--profile", type=int, default=0, metavar="N")
    ap.add_argument("--tree", type=Path, default=None, metavar="DIR")
    args = ap.parse_args(argv)
    if args.tree is not None:
        sys.path.insert(0, str(args.tree.resolve()))
    from gcode.toolpaths import generate_toolpaths

    for model in args.models:
        sliced, plan, config = prepared(model, args.layer_height)
        best_cpu, best_wall, result = float("inf"), float("inf"), None
        for run in range(max(1, args.runs)):
            profiler = None
            if args.profile and run == args.runs - 1:
                import cProfile
                profiler = cProfile.Profile()
                profiler.enable()
            c0, w0 = time.process_time(), time.perf_counter()
            result = generate_toolpaths(sliced, config.toolpaths, config.printer, name=model,
                                        supports=plan)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            if profiler is not None:
                profiler.disable()
                import pstats
                pstats.Stats(profiler).sort_stats("tottime").print_stats(args.profile)
            best_cpu, best_wall = min(best_cpu, cpu), min(best_wall, wall)
        paths = sum(len(layer.paths) for layer in result.layers)
        load = os.getloadavg()
        tree = f" [{args.tree}]" if args.tree is not None else ""
        print(f"{model}{tree} @ {args.layer_height:g} mm: toolpaths {best_cpu:.2f} s CPU, "
              f"{best_wall:.2f} s wall (best of {args.runs}); {len(result.layers)} layers, "
              f"{paths} paths; target <= 3 s CPU (bunny); load average "
              f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

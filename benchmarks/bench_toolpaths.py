"""CPU and wall seconds of the toolpath stage alone, per model.

    python benchmarks/bench_toolpaths.py [--models bunny fandisk rocker-arm]
                                         [--layer-height 0.2] [--runs 1] [--profile N]
                                         [--workers N] [--tree /work/main [--tree ...]]

Each model is loaded, sliced with its build direction as it stands (as
``slicerd slice MODEL --no-optimize --layer-height 0.2``, default profile,
supports as configured) and its support plan made, outside the clock; then
``gcode.toolpaths.generate_toolpaths`` runs ``--runs`` times and the median
process CPU time (``time.process_time``, all threads of this process), the
median CPU of its worker processes (``RUSAGE_CHILDREN``, the forked per-layer
workers, counted once they are joined) and the median wall time are printed
with the load average (``os.getloadavg()``) of the moment, and the number of
path vertices (what the writer turns into G1 lines). ``--workers`` overrides
``toolpaths.workers`` (0 = auto).
Target (issue 17): <= 3 s CPU on the bunny at 0.2 mm. ``--profile N`` prints
cProfile's N most expensive functions (by own time) of the last run instead of
nothing. ``--tree DIR`` imports slicerd from another checkout (DIR) instead of
this one, for a before/after figure on the same machine; given more than once
(``--tree A --tree B``) the trees' runs are interleaved (each run of each tree
in its own process, A B A B ...), so that both see the same load.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
MODELS = REPO / "tests" / "models"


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


def _children_cpu_s() -> float:
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _interleaved(args) -> int:
    """Each run of each tree in its own process, the trees taking turns; medians."""
    import json
    import statistics
    import subprocess

    for model in args.models:
        got: dict[Path, list[dict]] = {tree: [] for tree in args.tree}
        for _ in range(max(1, args.runs)):
            for tree in args.tree:
                cmd = [sys.executable, __file__, "--models", model, "--layer-height",
                       str(args.layer_height), "--workers", str(args.workers), "--json",
                       "--tree", str(tree)]
                out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
                got[tree].append(json.loads(out.strip().splitlines()[-1]))
        load = os.getloadavg()
        for tree, runs in got.items():
            med = {k: statistics.median(r[k] for r in runs)
                   for k in ("cpu_s", "workers_cpu_s", "wall_s")}
            each = " ".join(f"{r['wall_s']:.2f}" for r in runs)
            print(f"{model} [{tree}] @ {args.layer_height:g} mm: toolpaths {med['cpu_s']:.2f} s "
                  f"CPU here + {med['workers_cpu_s']:.2f} s in workers, {med['wall_s']:.2f} s "
                  f"wall (median of {len(runs)}, walls "
                  f"{each}); {runs[0]['paths']} paths, "
                  f"{runs[0]['vertices']} vertices; load average now "
                  f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["bunny"])
    ap.add_argument("--layer-height", type=float, default=0.2)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--profile", type=int, default=0, metavar="N")
    ap.add_argument("--workers", type=int, default=0, metavar="N")
    ap.add_argument("--tree", type=Path, action="append", default=[], metavar="DIR")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if len(args.tree) > 1:
        return _interleaved(args)
    tree = args.tree[0] if args.tree else None
    if tree is not None:
        sys.path.insert(0, str(tree.resolve()))
    import dataclasses
    import json
    import statistics

    from gcode.toolpaths import generate_toolpaths

    for model in args.models:
        sliced, plan, config = prepared(model, args.layer_height)
        settings = config.toolpaths
        if args.workers:
            settings = dataclasses.replace(settings, workers=args.workers)
        cpus, children, walls, result = [], [], [], None
        for run in range(max(1, args.runs)):
            profiler = None
            if args.profile and run == args.runs - 1:
                import cProfile
                profiler = cProfile.Profile()
                profiler.enable()
            c0, k0, w0 = time.process_time(), _children_cpu_s(), time.perf_counter()
            result = generate_toolpaths(sliced, settings, config.printer, name=model,
                                        supports=plan)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
            children.append(_children_cpu_s() - k0)
            if profiler is not None:
                profiler.disable()
                import pstats
                pstats.Stats(profiler).sort_stats("tottime").print_stats(args.profile)
        paths = sum(len(layer.paths) for layer in result.layers)
        vertices = sum(len(p.points) for layer in result.layers for p in layer.paths)
        load = os.getloadavg()
        cpu, child, wall = (statistics.median(x) for x in (cpus, children, walls))
        if args.json:
            print(json.dumps({"cpu_s": cpu, "workers_cpu_s": child, "wall_s": wall,
                              "paths": paths, "vertices": vertices, "load": load}))
            continue
        where = f" [{tree}]" if tree is not None else ""
        print(f"{model}{where} @ {args.layer_height:g} mm: toolpaths {cpu:.2f} s CPU here + "
              f"{child:.2f} s in workers, {wall:.2f} s wall (median of {args.runs}); "
              f"{len(result.layers)} layers, {paths} paths, {vertices} vertices; target <= 3 s "
              f"CPU (bunny); load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

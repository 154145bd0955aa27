"""Every shared model (and the mis-wound, self-intersecting and scan-like meshes
of the tests) through slicing, supports and toolpaths in many random build
directions: a long run of what ``tests/gcode/test_random_orientations.py`` does a
few of.

    python benchmarks/random_orientations.py [--per-model 200] [--layer-height 0.4]
                                             [--size-mm 0] [--model teapot.stl ...]

Full size by default (``--size-mm`` > 0 scales each model to that largest
extent); directions that do not fit the printer are skipped (they are refused
with a one-line error, as the pipeline does) and counted. Every direction goes
through ``orientation_cases.run`` with its checks (each layer's area against the
facets' section on closed meshes and the broken cases' closed originals, paths on
every layer with a region, the G-code file check and extrusions at every such
layer's Z). Prints each failure as it happens (with the direction and the
exception, so it can be replayed with ``slicerd slice MODEL --direction=X,Y,Z``),
then per model the directions run, the layers GEOS failed on and the toolpaths
repaired, the worst layer's area difference, the seconds per direction, and the
load average; exits 1 if any direction failed. Models run fastest first.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from gcode.errors import InputError  # noqa: E402
from orientation_cases import SHARED, cases, random_directions, references, run  # noqa: E402

# fastest first, so a run stopped early has covered the most models
ORDER = ("mis-wound", "crossing", "holey-scan", "xyz-cube.stl", "teapot.stl", "tray-oversize.stl",
         "bottle.stl", "fandisk.stl", "rocker-arm.stl", "featuretype.stl", "bunny.stl")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-model", type=int, default=200)
    parser.add_argument("--layer-height", type=float, default=0.4)
    parser.add_argument("--size-mm", type=float, default=0.0,
                        help="scale each model to this largest extent (0: as it is)")
    parser.add_argument("--seed", type=int, default=14)
    parser.add_argument("--model", nargs="*", default=None,
                        help="model names: shared file names and mis-wound, crossing, "
                             "holey-scan (default: all of them)")
    args = parser.parse_args()
    size = args.size_mm or None
    models = cases(ROOT / "tests" / "models", size,
                   shared=tuple(n for n in SHARED if not args.model or n in args.model))
    refs = references(size)
    chosen = args.model or ORDER
    models = {k: models[k] for k in sorted(models, key=lambda k: ORDER.index(k)
                                              if k in ORDER else len(ORDER)) if k in chosen}
    started = time.perf_counter()
    failed_total = 0
    for name, mesh in models.items():
        start = time.perf_counter()
        done = refused = repaired = 0
        worst = 0.0
        failures = []
        for direction in random_directions(args.per_model, args.seed + sum(map(ord, name))):
            text = ",".join(f"{c:.6f}" for c in direction)
            try:
                result = run(mesh, direction, args.layer_height, check_gcode=True,
                             reference=refs.get(name))
            except InputError as exc:
                if "does not fit" in str(exc):
                    refused += 1
                    continue
                failures.append((text, f"InputError: {exc}"))
            except Exception as exc:      # the failure this script looks for
                where = traceback.extract_tb(exc.__traceback__)[-1]
                failures.append((text, f"{type(exc).__name__}: {str(exc)[:200]} "
                                       f"({Path(where.filename).name}:{where.lineno})"))
            else:
                done += 1
                repaired += result["repaired_layers"]
                worst = max(worst, result["area_off"])
                continue
            print(f"  {name} FAILED --direction={failures[-1][0]}: {failures[-1][1]}",
                  flush=True)
        seconds = time.perf_counter() - start
        tried = args.per_model - refused
        load = os.getloadavg()
        print(f"{name}: {done}/{tried} directions passed ({refused} did not fit), "
              f"{repaired} layers repaired in the toolpaths, worst layer area off the facets' "
              f"section {100 * worst:.3f} %, {seconds / max(1, args.per_model):.2f} s per "
              f"direction ({seconds:.0f} s); load average {load[0]:.2f}", flush=True)
        failed_total += len(failures)
    print(f"random_orientations: {failed_total} failures in {time.perf_counter() - started:.0f} s; "
          f"load average "
          f"{' / '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 1 if failed_total else 0


if __name__ == "__main__":
    sys.exit(main())

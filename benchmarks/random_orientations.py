"""Every shared model (and the mis-wound, self-intersecting and scan-like meshes
of the tests) through slicing, supports and toolpaths in many random build
directions: a long run of what ``tests/test_random_orientations.py`` does a
few of.

    python benchmarks/random_orientations.py [--per-model 200] [--layer-height 0.4]
                                             [--size-mm 0] [--model teapot.stl ...]

Full size by default (``--size-mm`` > 0 scales each model to that largest
extent); directions that do not fit the printer are skipped (they are refused
with a one-line error, as the pipeline does) and counted. Prints, per model,
the directions run, the failures (with the direction and the exception, so a
failure can be replayed with ``slicerd slice MODEL --direction=X,Y,Z``), the
layers GEOS failed on and the toolpaths repaired, the seconds per direction,
and the load average; exits 1 if any direction failed.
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
from orientation_cases import SHARED, cases, random_directions, run  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-model", type=int, default=200)
    parser.add_argument("--layer-height", type=float, default=0.4)
    parser.add_argument("--size-mm", type=float, default=0.0,
                        help="scale each model to this largest extent (0: as it is)")
    parser.add_argument("--seed", type=int, default=14)
    parser.add_argument("--model", nargs="*", default=None,
                        help="shared model file names (default: all of them)")
    args = parser.parse_args()
    models = cases(ROOT.parent / "shared" / "models", args.size_mm or None,
                   shared=tuple(args.model) if args.model else SHARED)
    if args.model:
        models = {k: v for k, v in models.items() if k in args.model}
    failed_total = 0
    for name, mesh in models.items():
        start = time.perf_counter()
        done = refused = repaired = 0
        failures = []
        for direction in random_directions(args.per_model, args.seed + sum(map(ord, name))):
            text = ",".join(f"{c:.6f}" for c in direction)
            try:
                result = run(mesh, direction, args.layer_height)
            except InputError as exc:
                if "does not fit" in str(exc):
                    refused += 1
                    continue
                failures.append((text, f"InputError: {exc}"))
            except Exception as exc:      # the failure this script looks for
                where = traceback.extract_tb(exc.__traceback__)[-1]
                failures.append((text, f"{type(exc).__name__}: {str(exc)[:160]} "
                                       f"({Path(where.filename).name}:{where.lineno})"))
            else:
                done += 1
                repaired += result["repaired_layers"]
        seconds = time.perf_counter() - start
        tried = args.per_model - refused
        load = os.getloadavg()
        print(f"{name}: {done}/{tried} directions passed ({refused} did not fit), "
              f"{repaired} layers repaired in the toolpaths, "
              f"{seconds / max(1, args.per_model):.2f} s per direction; "
              f"load average {load[0]:.2f}", flush=True)
        for text, what in failures:
            print(f"  FAILED --direction={text}: {what}", flush=True)
        failed_total += len(failures)
    print(f"random_orientations: {failed_total} failures; load average "
          f"{' / '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 1 if failed_total else 0


if __name__ == "__main__":
    sys.exit(main())

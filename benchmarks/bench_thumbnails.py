"""G-code thumbnails: their cost next to the G-code writing they are part of.

    python benchmarks/bench_thumbnails.py [--model tests/models/bunny.stl] [--runs 5]
                                          [--sizes 48x48,300x300] [--big]

Slices the model once through the pipeline (``--no-optimize`` at 0.2 mm, as
``bench_gcode.py``; no measured volume error) with thumbnails off, and takes
the anchor from that run: its ``write`` stage (moves, time estimate, G-code
text, file). Then renders the default thumbnails
(``gcode.thumbnails.thumbnail_lines``: picture, PNG, base64 comment lines) of the
same placed part ``--runs`` times and prints the median, per size too, and the
ratio thumbnails / write (target: well under 1). ``--big`` adds a 1.3 million
facet sphere, clustered before drawing (``gcode.thumbnails.MAX_FACETS``). Also
prints the one-off import of matplotlib's parts in a fresh process (the daemon's
forkserver preloads ``gcode.thumbnails``). The load average is
printed with every figure (2 shared cores: times are noisy).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DEFAULT_MODEL = REPO / "tests" / "models" / "bunny.stl"

from daemon.config import load_config  # noqa: E402
from gcode import thumbnails as th  # noqa: E402
from gcode.mesh import load_mesh, mesh_from_trimesh  # noqa: E402
from gcode.pipeline import load_kernels, run_pipeline  # noqa: E402
from gcode.settings import PrinterSettings, SlicerSettings, parse_thumbnail_size  # noqa: E402
from gcode.slicer import place_mesh, solid_for_slicing  # noqa: E402


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def median_s(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def import_seconds() -> float:
    code = ("import time; t = time.perf_counter(); import matplotlib.figure, matplotlib.image, "
            "matplotlib.backends.backend_agg; print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--sizes", default="48x48,300x300")
    ap.add_argument("--big", action="store_true")
    args = ap.parse_args()
    if not args.model.exists():
        sys.exit(f"bench_thumbnails: {args.model}: no such model")
    sizes = tuple(parse_thumbnail_size(s) for s in args.sizes.split(","))
    load_kernels()

    config = load_config(None, ["gcode.thumbnails=[]"])
    with tempfile.TemporaryDirectory() as tmp:
        result = run_pipeline(args.model, config, Path(tmp) / "out.gcode",
                              optimize_direction=False, layer_height_mm=0.2, measure=False)
    write_s = result.seconds["write"]
    print(f"anchor: G-code write stage of {args.model.name} at 0.2 mm ({result.gcode_lines} "
          f"lines): {write_s * 1000:.0f} ms ({load()})")

    mesh = load_mesh(args.model)
    placed = place_mesh(solid_for_slicing(mesh, SlicerSettings()), result.direction,
                        PrinterSettings())
    facets = len(placed.mesh.faces)
    th.thumbnail_lines(placed, sizes)                       # warm
    lines = th.thumbnail_lines(placed, sizes)
    total = median_s(lambda: th.thumbnail_lines(placed, sizes), args.runs)
    print(f"thumbnails {args.sizes} of {args.model.name} ({facets} facets), "
          f"{len(lines)} comment lines, {sum(len(x) + 1 for x in lines)} bytes: "
          f"median {total * 1000:.0f} ms of {args.runs} ({load()})")
    for size in sizes:
        one = median_s(lambda size=size: th.thumbnail_lines(placed, (size,)), args.runs)
        print(f"  {size[0]}x{size[1]} alone: {one * 1000:.0f} ms ({load()})")
    print(f"ratio thumbnails / G-code write: {total / write_s:.2f} (target well under 1)")
    print(f"matplotlib import in a fresh process (once): {import_seconds() * 1000:.0f} ms "
          f"({load()})")

    if args.big:
        import trimesh

        sphere = mesh_from_trimesh("sphere.stl", trimesh.creation.icosphere(subdivisions=8,
                                                                            radius=40))
        big = place_mesh(sphere, (0.0, 0.0, 1.0), PrinterSettings())
        big_s = median_s(lambda: th.thumbnail_lines(big, sizes), max(1, args.runs // 2))
        print(f"thumbnails of a {len(sphere.faces)}-facet sphere (clustered above "
              f"{th.MAX_FACETS} facets): median {big_s * 1000:.0f} ms ({load()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

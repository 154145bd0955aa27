"""Optimizer time on the Stanford bunny with the paper's 200 x 20 GSO.

Prints the median wall time of ``gcode.optimizer.optimize`` (mesh loading
excluded, everything the optimizer does included: objective arrays, convex hull,
screen, GSO, exact re-ranking and polish), evaluations per second, and the ratio
to the issue's target of 0.1 s (what the Tweaker-3 orientation tool takes on
this model; Tweaker-3 is not packaged for this machine, so it is not run here).

It also prints the one-off cost a process pays before its first optimization:
loading numba's compiled kernels from its cache (or compiling them, on the first
run after an install), and the first optimization after that.

    python benchmarks/bench_optimizer.py [MODEL] [--repeat N] [--profile paper|default]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # as the slicerd command does

from daemon.config import load_config          # noqa: E402
from gcode.mesh import load_mesh               # noqa: E402
from gcode.optimizer import optimize           # noqa: E402
from gcode.pipeline import load_kernels        # noqa: E402

TARGET_S = 0.1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?", default=str(REPO / "tests" / "models" / "bunny.stl"))
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--profile", choices=("paper", "default"), default="paper")
    args = ap.parse_args()
    config = load_config(REPO / "config" / "paper.yaml" if args.profile == "paper" else None)
    mesh = load_mesh(args.model, config.mesh)
    kernels_s = load_kernels()
    first = time.perf_counter()
    optimize(mesh, config.objective, config.optimizer, config.printer)
    first_s = time.perf_counter() - first
    times, result = [], None
    for _ in range(args.repeat):
        start = time.perf_counter()
        result = optimize(mesh, config.objective, config.optimizer, config.printer)
        times.append(time.perf_counter() - start)
    median = statistics.median(times)
    print(f"model                {Path(args.model).name} ({mesh.facet_count} facets), "
          f"profile {args.profile}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")
    print(f"GSO                  {config.optimizer.iterations} iterations x "
          f"{config.optimizer.population} members, {result.evaluations} evaluations")
    print(f"optimizer time       median {median * 1000:.1f} ms, min {min(times) * 1000:.1f} ms "
          f"over {args.repeat} runs")
    print(f"evaluations/s        {result.evaluations / median:,.0f}")
    print(f"once a process       kernels loaded in {kernels_s:.2f} s (compiled if > 5 s), "
          f"first optimization {first_s * 1000:.1f} ms")
    print(f"result               Y = {result.objective:.3f} at h = {result.layer_height_mm:.4f} mm "
          f"(as placed: {result.objective_as_placed:.3f})")
    print(f"target               {TARGET_S * 1000:.0f} ms (Tweaker-3 on this model); "
          f"ratio {median / TARGET_S:.2f}x the target")
    if result.objective_form == "printable":
        print(f"terms                time {result.time_s / 3600:.2f} h, support estimate "
              f"{result.support_mm3:,.0f} mm^3, bed contact {result.bed_contact_mm2:.1f} mm^2, "
              f"dV {result.volume_error_mm3:.1f} mm^3")
    print(f"load average         {' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

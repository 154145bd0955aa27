"""The slicing progress's cost: the bunny with and without it, in the same run.

    python benchmarks/bench_progress.py [--model tests/models/bunny.stl] [--rounds 3]

Runs :func:`gcode.pipeline.run_pipeline` on the model (the optimizer on, the
default profile, no measured volume error: it runs beside the stages in a
child and would only add noise) once to warm up (lazy imports, caches: not
counted), then ``--rounds`` times each way, interleaved (without, with,
without, with, ...), so both see the same machine. "With" is
what ``slicerd slice`` does on a terminal: the tracker's reports drawn as tqdm
bars (:class:`daemon.cli.stages.StageDisplay`, live, into /dev/null).

Prints each run's wall seconds and CPU seconds (this process and its
children, the layer workers and the thumbnails' child, once reaped), the
medians and their ratios, and, since two shared cores make the wall times
noisy by more than the cost itself, the cost counted directly: the seconds spent in the display callback (timed around each
call) plus the tracker's calls from the layer workers (counted in the run,
timed in a loop of a million) as a share of the run. The load average is
printed with every figure.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DEFAULT_MODEL = REPO / "tests" / "models" / "bunny.stl"

from daemon.cli.stages import StageDisplay  # noqa: E402
from daemon.config import load_config  # noqa: E402
from gcode import pipeline  # noqa: E402
from gcode.progress import ProgressTracker  # noqa: E402


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


class Counting(ProgressTracker):
    """The pipeline's tracker, counting the calls the layer workers' results make."""

    calls = 0

    def layers_done(self, count: int) -> None:
        Counting.calls += 1
        super().layers_done(count)


def cpu_s() -> float:
    """CPU seconds of this process and its reaped children so far."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def tracker_call_s() -> float:
    """One ``layers_done`` call's seconds (a stage with passes, reports throttled)."""
    tracker = ProgressTracker(lambda report: None)
    tracker.stage("toolpaths")
    n = 1_000_000
    tracker.begin_pass(n)
    start = time.perf_counter()
    for _ in range(n):
        tracker.layers_done(1)
    return (time.perf_counter() - start) / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(DEFAULT_MODEL))
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    config = load_config()
    print(f"kernels loaded in {pipeline.load_kernels():.2f} s; {load()}")
    out = Path(tempfile.mkdtemp(prefix="bench-progress-")) / "model.gcode"
    plain, shown, callback_s, calls, reports = [], [], [], [], []
    plain_cpu, shown_cpu = [], []
    start = time.perf_counter()
    pipeline.run_pipeline(args.model, config, out, measure=False)
    print(f"warm-up run {time.perf_counter() - start:.2f} s (not counted); {load()}", flush=True)
    with open(os.devnull, "w") as devnull:
        for i in range(args.rounds):
            start, cpu = time.perf_counter(), cpu_s()
            pipeline.run_pipeline(args.model, config, out, measure=False)
            plain.append(time.perf_counter() - start)
            plain_cpu.append(cpu_s() - cpu)
            print(f"round {i + 1}: without progress {plain[-1]:.2f} s (CPU {plain_cpu[-1]:.2f} s); "
                  f"{load()}", flush=True)

            display = StageDisplay(devnull, live=True)
            spent = [0.0, 0]

            def on_progress(report) -> None:
                t = time.perf_counter()
                display(report)
                spent[0] += time.perf_counter() - t
                spent[1] += 1

            Counting.calls = 0
            pipeline.ProgressTracker = Counting
            try:
                start, cpu = time.perf_counter(), cpu_s()
                pipeline.run_pipeline(args.model, config, out, measure=False,
                                      on_progress=on_progress)
                shown.append(time.perf_counter() - start)
                shown_cpu.append(cpu_s() - cpu)
            finally:
                pipeline.ProgressTracker = ProgressTracker
                display.close()
            callback_s.append(spent[0])
            reports.append(spent[1])
            calls.append(Counting.calls)
            print(f"round {i + 1}: with progress    {shown[-1]:.2f} s (CPU {shown_cpu[-1]:.2f} s; "
                  f"{spent[1]} reports, "
                  f"{spent[0] * 1000:.1f} ms drawing them, {Counting.calls} calls from the "
                  f"layer passes); {load()}", flush=True)
    a, b = statistics.median(plain), statistics.median(shown)
    c, d = statistics.median(plain_cpu), statistics.median(shown_cpu)
    print(f"median CPU without {c:.2f} s, with {d:.2f} s: ratio {d / c:.3f} "
          f"({100 * (d / c - 1):+.1f} %); each round's: "
          f"{', '.join(f'{y / x:.3f}' for x, y in zip(plain_cpu, shown_cpu))}; {load()}")
    per_call = tracker_call_s()
    counted = statistics.median(callback_s) + statistics.median(calls) * per_call
    print(f"median without {a:.2f} s, with {b:.2f} s: ratio {b / a:.3f} "
          f"({100 * (b / a - 1):+.1f} %, wall time, noisy); fastest without {min(plain):.2f} s, "
          f"with {min(shown):.2f} s ({100 * (min(shown) / min(plain) - 1):+.1f} %); each "
          f"round's with / without: {', '.join(f'{y / x:.3f}' for x, y in zip(plain, shown))}; "
          f"{load()}")
    print(f"counted: {counted * 1000:.1f} ms a run (drawing {statistics.median(callback_s) * 1000:.1f}"
          f" ms, {statistics.median(calls):.0f} tracker calls x {per_call * 1e6:.2f} us) = "
          f"{100 * counted / a:.3f} % of the run; {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

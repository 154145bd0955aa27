"""Whole-process slicing time: slicerd vs PrusaSlicer on the same model and settings.

    python benchmarks/bench_gcode.py [--model ../shared/models/bunny.stl] [--runs 3]

Times ``slicerd slice MODEL --no-optimize --layer-height 0.2 -o OUT.gcode`` as a
process (start-up, load, slice, measure, toolpaths, G-code) next to the
anchor, ``prusa-slicer --export-gcode --layer-height 0.2`` (Debian package
``prusa-slicer``), with equal walls, skins, infill, widths and skirt, runs
interleaved so both see the same machine load. Prints the median wall time of
each, the ratio slicerd / PrusaSlicer (target <= 1.0), and for reference both
programs' own print-time estimates and filament.
"""

from __future__ import annotations

import argparse
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO.parent / "shared" / "models" / "bunny.stl"

# Equal settings on both sides (slicerd's defaults, spelled out for PrusaSlicer).
PRUSA_OPTIONS = [
    "--layer-height", "0.2", "--first-layer-height", "0.2",
    "--nozzle-diameter", "0.4", "--filament-diameter", "1.75",
    "--extrusion-width", "0.45", "--first-layer-extrusion-width", "0.45",
    "--perimeters", "2", "--top-solid-layers", "4", "--bottom-solid-layers", "3",
    "--top-solid-min-thickness", "0.7", "--bottom-solid-min-thickness", "0.7",
    "--fill-density", "20%", "--fill-pattern", "grid", "--fill-angle", "45",
    "--infill-overlap", "25%", "--solid-infill-below-area", "70",
    "--skirts", "1", "--skirt-distance", "6",
    "--bed-shape", "0x0,220x0,220x220,0x220", "--center", "110,110",
    "--gcode-flavor", "marlin2", "--retract-length", "0.8",
    "--temperature", "210", "--first-layer-temperature", "215",
    "--bed-temperature", "60", "--first-layer-bed-temperature", "60",
]


def run_timed(cmd: list[str]) -> float:
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"bench_gcode: {' '.join(cmd[:3])} ... failed ({proc.returncode}):\n"
                 f"{proc.stderr[-2000:]}")
    return seconds


def summary(path: Path) -> str:
    text = path.read_text(errors="replace")
    est = re.search(r"estimated printing time \(normal mode\) = (.+)", text)
    fil = re.search(r"filament used \[mm\] = ([0-9.]+)", text)
    return (f"estimated print {est.group(1).strip() if est else '?'}, "
            f"filament {float(fil.group(1)) / 1000 if fil else float('nan'):.2f} m, "
            f"{text.count(chr(10))} lines")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    if not args.model.exists():
        sys.exit(f"bench_gcode: {args.model}: no such model")
    prusa = shutil.which("prusa-slicer")
    if prusa is None:
        sys.exit("bench_gcode: prusa-slicer not found (apt-get install -y prusa-slicer)")
    slicerd = shutil.which("slicerd")
    base = [slicerd] if slicerd else [sys.executable, "-m", "daemon.cli"]
    print(f"load average {Path('/proc/loadavg').read_text().strip()}")
    with tempfile.TemporaryDirectory() as tmp:
        ours_out, theirs_out = Path(tmp) / "slicerd.gcode", Path(tmp) / "prusa.gcode"
        ours_cmd = base + ["slice", str(args.model), "--no-optimize", "--layer-height", "0.2",
                           "-o", str(ours_out)]
        theirs_cmd = [prusa, "--export-gcode", *PRUSA_OPTIONS, "-o", str(theirs_out),
                      str(args.model)]
        ours, theirs = [], []
        for _ in range(args.runs):
            ours.append(run_timed(ours_cmd))
            theirs.append(run_timed(theirs_cmd))
        a, b = statistics.median(ours), statistics.median(theirs)
        print(f"model        {args.model.name}, layer height 0.2 mm, 2 walls, 20 % grid infill, "
              f"4 top / 3 bottom (>= 0.7 mm), skirt; median of {args.runs} runs")
        print(f"slicerd      {a:7.2f} s   runs {', '.join(f'{t:.2f}' for t in ours)}   "
              f"({summary(ours_out)})")
        print(f"prusa-slicer {b:7.2f} s   runs {', '.join(f'{t:.2f}' for t in theirs)}   "
              f"({summary(theirs_out)})")
        print(f"ratio        {a / b:.2f} x PrusaSlicer's wall time (target <= 1.0)")
        print(f"load average {Path('/proc/loadavg').read_text().strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

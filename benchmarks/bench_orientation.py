"""Support needed at the default profile's orientation, against Tweaker-3's, measured
by PrusaSlicer.

For each shared model (bunny, fandisk, rocker-arm, teapot) the model (its holes
capped as slicerd slices it, or ``--as-loaded``) is rotated so the direction points up (``gcode.slicer.place_mesh``), written as STL, and sliced by
``prusa-slicer --export-gcode --support-material --layer-height 0.2``; the support
volume is the filament fed on ``;TYPE:Support material`` and ``;TYPE:Support material
interface`` lines (relative E) times the filament's cross-section. Three directions
per model: slicerd's default choice, Tweaker-3's (from issue 12) and the model as
given (+Z). Prints a table per model, the sums, the must-show checks (ours below
Tweaker-3's in sum, at most 1.1x on every model) and the load average. Beside the
support: the modelled estimate, dV at the chosen layer height, the flat face on the bed
and the first layer's section area (at half the first layer's height).

    python benchmarks/bench_orientation.py [--models bunny,fandisk,...] [--profile default]
                                           [--as-loaded]
"""

from __future__ import annotations

import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # as the slicerd command does

import numpy as np                              # noqa: E402

from daemon.config import load_config           # noqa: E402
from gcode.mesh import load_mesh                # noqa: E402
from gcode.objective import evaluate_terms      # noqa: E402
from gcode.optimizer import optimize            # noqa: E402
from gcode.pipeline import load_kernels         # noqa: E402
from gcode.slicer import cross_sections, place_mesh, solid_for_slicing   # noqa: E402

MODELS = REPO / "tests" / "models"
# Tweaker-3's choices, issue 12 (its default, extended mode off)
TWEAKER = {
    "bunny": (-0.494, -0.253, 0.832),
    "fandisk": (0.0, 0.0, -1.0),
    "rocker-arm": (1.0, 0.0, 0.0),
    "teapot": (0.0, 0.0, 1.0),
}
LAYER_HEIGHT_MM = 0.2
_TYPE = re.compile(r";TYPE:(.*)")
_E = re.compile(r"\bE(-?[\d.]+)")


def write_stl(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary STL of triangles (normals left 0: PrusaSlicer recomputes them)."""
    tri = vertices[faces].astype(np.float32)                 # (s, 3, 3)
    rows = np.zeros((len(faces), 12), dtype=np.float32)
    rows[:, 3:] = tri.reshape(-1, 9)
    data = np.zeros(len(faces), dtype=[("r", np.float32, 12), ("a", np.uint16)])
    data["r"] = rows
    with open(path, "wb") as fh:
        fh.write(b"\0" * 80)
        fh.write(np.uint32(len(faces)).tobytes())
        fh.write(data.tobytes())


def support_volume_mm3(gcode: str, filament_diameter_mm: float) -> float:
    """Filament fed on support lines (relative E), as volume."""
    fed, on_support = 0.0, False
    for line in gcode.splitlines():
        if line.startswith(";TYPE:"):
            kind = _TYPE.match(line).group(1).strip()
            on_support = kind in ("Support material", "Support material interface")
            continue
        if on_support and line.startswith("G1 ") and ("X" in line or "Y" in line):
            m = _E.search(line.split(";", 1)[0])
            if m and float(m.group(1)) > 0:
                fed += float(m.group(1))
    return fed * math.pi * (filament_diameter_mm / 2) ** 2


def first_layer_mm2(mesh, direction, config) -> float:
    """Area of the part's section at half the first layer's height (where the
    slicer cuts layer 0), holes capped as the slicer does."""
    solid = solid_for_slicing(mesh, config.slicer)
    placed = place_mesh(solid, np.asarray(direction, dtype=np.float64), config.printer)
    return float(cross_sections(placed, [config.printer.first_layer_height_mm / 2],
                                config.slicer)[0].area)


def prusa_support(mesh, direction, printer, work: Path) -> float:
    placed = place_mesh(mesh, np.asarray(direction, dtype=np.float64), printer)
    stl = work / "part.stl"
    out = work / "part.gcode"
    write_stl(stl, placed.vertices, mesh.faces)
    subprocess.run(["prusa-slicer", "--export-gcode", "--support-material",
                    "--layer-height", str(LAYER_HEIGHT_MM), "--use-relative-e-distances",
                    "--filament-diameter", str(printer.filament_diameter_mm),
                    "--nozzle-diameter", str(printer.nozzle_diameter_mm),
                    "--output", str(out), str(stl)],
                   check=True, capture_output=True, text=True, timeout=900)
    return support_volume_mm3(out.read_text(), printer.filament_diameter_mm)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(TWEAKER))
    ap.add_argument("--profile", default="default", help="a shipped profile name or a file")
    ap.add_argument("--as-loaded", action="store_true",
                    help="give PrusaSlicer the mesh as loaded, holes and all (default: with "
                         "its holes capped, the solid slicerd slices: slicer.cap_holes)")
    args = ap.parse_args()
    config = load_config(None if args.profile == "default" else args.profile)
    load_kernels()
    names = [n for n in args.models.split(",") if n]
    sums = {"ours": 0.0, "tweaker": 0.0, "given": 0.0}
    worst_ratio = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name in names:
            mesh = load_mesh(MODELS / f"{name}.stl", config.mesh)
            start = time.perf_counter()
            o = optimize(mesh, config.objective, config.optimizer, config.printer)
            seconds = time.perf_counter() - start
            # PrusaSlicer mends an open mesh its own way: on the bunny (5 holes in the base)
            # lying on its side it supported 39,593 mm3 as loaded and 16,015 mm3 capped
            solid = mesh if args.as_loaded else solid_for_slicing(mesh, config.slicer)
            rows = [("ours", o.direction), ("tweaker", TWEAKER[name]), ("given", (0.0, 0.0, 1.0))]
            measured = {}
            print(f"\n{name} ({mesh.facet_count} facets, PrusaSlicer given it "
                  f"{'as loaded' if args.as_loaded else 'with holes capped'}), "
                  f"profile {args.profile}: optimize "
                  f"{seconds:.3f} s, layer height {o.layer_height_mm:.2f} mm")
            print(f"  {'':8} {'direction':>26} {'support mm3':>12} {'estimate mm3':>13} "
                  f"{'dV mm3 (h)':>11} {'contact mm2':>12} {'layer 0 mm2':>12}")
            for label, d in rows:
                d = np.asarray(d, dtype=np.float64) / np.linalg.norm(d)
                measured[label] = prusa_support(solid, d, config.printer, work)
                terms = evaluate_terms(mesh, d, o.layer_height_mm, config.objective)
                sums[label] += measured[label]
                print(f"  {label:8} ({d[0]:+.3f}, {d[1]:+.3f}, {d[2]:+.3f})   "
                      f"{measured[label]:12,.0f} {terms.support_mm3:13,.0f} "
                      f"{terms.volume_error_mm3:11.1f} {terms.bed_contact_mm2:12.1f} "
                      f"{first_layer_mm2(mesh, d, config):12.1f}")
            ratio = measured["ours"] / measured["tweaker"] if measured["tweaker"] > 0 else (
                0.0 if measured["ours"] == 0 else math.inf)
            worst_ratio = max(worst_ratio, ratio if measured["ours"] > 1.0 else 0.0)
            print(f"  ratio ours / Tweaker-3 {ratio:.3f}; ours minus Tweaker-3 "
                  f"{measured['ours'] - measured['tweaker']:+,.0f} mm3")
    print(f"\nsum over {', '.join(names)}: ours {sums['ours']:,.0f} mm3, Tweaker-3 "
          f"{sums['tweaker']:,.0f} mm3, as given {sums['given']:,.0f} mm3")
    print(f"checks: sum below Tweaker-3's: {sums['ours'] < sums['tweaker']}; worst ratio "
          f"{worst_ratio:.3f} (<= 1.1: {worst_ratio <= 1.1}; a model where ours is 0 counts 0)")
    print(f"load average {Path('/proc/loadavg').read_text().split()[:3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

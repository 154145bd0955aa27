"""Support volume and unsupported extrusion: slicerd vs PrusaSlicer, same part, same orientation.

    python benchmarks/bench_supports.py [--models bunny,teapot,rocker-arm,fandisk]
                                        [--directions default,z,tweaker] [--out DIR]

For each model and build direction the part is placed once the way slicerd
places it (``gcode.slicer.place_mesh``: the direction turned to +Z, lowest
point on the bed, bounding box centred on the 220 x 220 bed; the capped mesh
slicerd slices) and written as an STL in bed coordinates. slicerd slices the
model file with ``--direction X,Y,Z`` (its default profile: supports auto);
PrusaSlicer 2.5 slices the placed STL with ``--support-material
--dont-arrange`` at slicerd's layer height, its default support settings
otherwise. Both G-codes are read by the same analyser (tests/gcode_analyser.py,
no slicer code): support volume (;TYPE:SUPPORT* / ;TYPE:Support material*),
unsupported extrusion (% of the printed volume) and wall times, with the load
average before and after each pair (2 shared cores: times are noisy).

Directions: ``default`` is what ``slicerd optimize MODEL --json`` picks now,
``z`` is (0, 0, 1), ``tweaker`` is Tweaker-3's (bunny (-0.494, -0.253, 0.832),
fandisk (0, 0, -1), rocker-arm (1, 0, 0), teapot (0, 0, 1)), for which the
issue quotes PrusaSlicer's support volumes 39,723 / 0 / 6,515 / 1,453 mm^3.

    python benchmarks/bench_supports.py --stage-cpu [--models bunny] [--runs 3] [--tree DIR]
                                        [--direction X,Y,Z] [--layer-height MM]

``--stage-cpu``: the support stage alone (``gcode.supports.plan_supports`` on one
worker, the model upright at 0.2 mm as ``slicerd slice --no-optimize`` slices it,
default profile; ``--direction`` and ``--layer-height`` slice it as ``slicerd slice
--direction X,Y,Z --layer-height MM`` does instead, e.g. at the optimizer's choice):
its least CPU seconds (``time.process_time``) of ``--runs`` in a fresh process, and
the plan's body, interface and overhang areas summed over layers; with ``--tree DIR``
the same from another checkout, interleaved, each run with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
MODELS = REPO / "tests" / "models"

from daemon.config import load_config  # noqa: E402
from gcode.mesh import load_mesh  # noqa: E402
from gcode.slicer import place_mesh, solid_for_slicing  # noqa: E402
from gcode_analyser import analyse, read_extrusions  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_gcode import SLICED_PRELUDE  # noqa: E402

TWEAKER = {"bunny": (-0.494, -0.253, 0.832), "fandisk": (0.0, 0.0, -1.0),
           "rocker-arm": (1.0, 0.0, 0.0), "teapot": (0.0, 0.0, 1.0)}
QUOTED_PRUSA_MM3 = {"bunny": 39723, "fandisk": 0, "rocker-arm": 6515, "teapot": 1453}
PRUSA_OPTIONS = ["--support-material", "--dont-arrange",
                 "--bed-shape", "0x0,220x0,220x220,0x220",
                 "--nozzle-diameter", "0.4", "--filament-diameter", "1.75",
                 "--first-layer-height", "0.2", "--gcode-flavor", "marlin2"]


def loadavg() -> str:
    return Path("/proc/loadavg").read_text().split(" ")[0]


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def run(cmd: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env())
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"bench_supports: {' '.join(cmd[:4])} ... failed ({proc.returncode}):\n"
                 f"{proc.stderr[-2000:]}")
    return seconds, proc.stdout


def optimizer_direction(model: Path) -> tuple[float, float, float]:
    _, out = run([sys.executable, "-m", "daemon.cli", "optimize", str(model), "--json"])
    return tuple(json.loads(out)["direction"])


def write_placed_stl(model: Path, direction, path: Path) -> None:
    """The part as slicerd places it (capped holes, bed coordinates), as binary STL."""
    config = load_config(None, [])
    placed = place_mesh(solid_for_slicing(load_mesh(model, config.mesh), config.slicer),
                        direction, config.printer)
    tri = placed.vertices[placed.mesh.faces].astype(np.float32)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    record = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    record["n"], record["v"] = normals, tri
    with open(path, "wb") as f:
        f.write(b"slicerd placed part".ljust(80, b" "))
        f.write(np.uint32(len(tri)).tobytes())
        f.write(record.tobytes())


def support_only(text: str) -> tuple[float, float]:
    """(support mm^3, nan): the support volume alone, without the (slow) layer analysis."""
    ex = read_extrusions(text)
    return float(ex.filament_mm[ex.support].sum() * np.pi * 1.75 ** 2 / 4), float("nan")


def bench(name: str, label: str, direction, out: Path, volume_only: bool = False) -> dict:
    model = MODELS / f"{name}.stl"
    d = ",".join(f"{v:.6f}" for v in direction)
    ours = out / f"{name}-{label}-slicerd.gcode"
    theirs = out / f"{name}-{label}-prusa.gcode"
    placed = out / f"{name}-{label}-placed.stl"
    load_before = loadavg()
    t_ours, text = run([sys.executable, "-m", "daemon.cli", "slice", str(model),
                        f"--direction={d}", "-o", str(ours), "--json"])
    rec = json.loads(text)
    h = rec["layer_height_mm"]
    write_placed_stl(model, direction, placed)
    t_theirs, _ = run(["prusa-slicer", "--export-gcode", *PRUSA_OPTIONS, "--layer-height",
                       f"{h:g}", "-o", str(theirs), str(placed)])
    if volume_only:
        (a_mm3, a_pct), (b_mm3, b_pct) = (support_only(p.read_text(errors="replace"))
                                          for p in (ours, theirs))
    else:
        a, b = (analyse(p.read_text(errors="replace")) for p in (ours, theirs))
        a_mm3, a_pct, b_mm3, b_pct = (a.support_mm3, a.unsupported_percent, b.support_mm3,
                                      b.unsupported_percent)
    return {"model": name, "direction": label, "vector": direction, "h": h,
            "ours_mm3": a_mm3, "prusa_mm3": b_mm3,
            "ours_unsupported": a_pct, "prusa_unsupported": b_pct,
            "ours_s": t_ours, "prusa_s": t_theirs, "load": f"{load_before}->{loadavg()}",
            "supports_s": rec["seconds"].get("supports", 0.0),
            "toolpaths_s": rec["seconds"].get("toolpaths", 0.0)}


STAGE_CPU = SLICED_PRELUDE + """
from gcode.supports import plan_supports
if sys.argv[3] != "z" or float(sys.argv[4]) != 0.2:     # --direction, --layer-height
    d = (0.0, 0.0, 1.0) if sys.argv[3] == "z" else tuple(map(float, sys.argv[3].split(",")))
    o = evaluate_fixed(mesh, d, float(sys.argv[4]), config.objective, config.printer)
    placed = place_mesh(solid_for_slicing(mesh, config.slicer), o.direction, config.printer)
    sliced = slice_mesh(placed, plan_for(placed, o.layer_height_mm, config.printer,
                                         config.slicer), config.slicer)
best = float("inf")
for _ in range(int(sys.argv[2])):
    start = time.process_time()
    plan = plan_supports(sliced, config.support, workers=1)
    best = min(best, time.process_time() - start)
body = sum(float(layer.body.area) for layer in plan.layers)
face = sum(float(layer.interface.area) for layer in plan.layers)
print(f"{best:.3f} {body:.1f} {face:.1f} {plan.overhang_mm2:.1f}")
"""


def stage_cpu(models: list[str], runs: int, tree: str | None, direction: str = "z",
              layer_height_mm: float = 0.2) -> int:
    trees = [("this tree", str(REPO))] + ([("--tree", str(Path(tree).resolve()))] if tree else [])
    print(f"load average at start: {Path('/proc/loadavg').read_text().strip()}; direction "
          f"{direction}, {layer_height_mm:g} mm")
    for name in models:
        for _ in range(runs):
            for label, path in trees:
                load = loadavg()
                proc = subprocess.run([sys.executable, "-c", STAGE_CPU, str(MODELS / f"{name}.stl"),
                                       "1", direction, str(layer_height_mm)],
                                      capture_output=True, text=True, cwd=path,
                                      env=dict(os.environ, PYTHONPATH=path))
                if proc.returncode != 0:
                    sys.exit(f"bench_supports: {label} failed:\n{proc.stderr[-2000:]}")
                cpu, body, face, over = proc.stdout.split()
                print(f"{name:<11} {label:<9} supports CPU {cpu} s; body {body} mm2, "
                      f"interface {face} mm2, overhang {over} mm2 (load {load})", flush=True)
    print(f"load average at end: {Path('/proc/loadavg').read_text().strip()}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default="bunny,teapot,rocker-arm,fandisk")
    p.add_argument("--directions", default="default,z,tweaker")
    p.add_argument("--out", help="keep the G-code here (default: a temporary folder)")
    p.add_argument("--volume-only", action="store_true",
                   help="support volumes only, no unsupported-extrusion analysis (minutes "
                        "faster on a 700-layer bunny); unsupported shows nan")
    p.add_argument("--stage-cpu", action="store_true",
                   help="the support stage's CPU seconds alone (one worker), --runs times")
    p.add_argument("--runs", type=int, default=3, help="--stage-cpu: rounds")
    p.add_argument("--tree", help="--stage-cpu: another checkout, interleaved")
    p.add_argument("--direction", default="z",
                   help="--stage-cpu: build direction X,Y,Z in model coordinates (default z: "
                        "upright)")
    p.add_argument("--layer-height", type=float, default=0.2,
                   help="--stage-cpu: layer height in mm (default 0.2)")
    args = p.parse_args(argv)
    if args.stage_cpu:
        models = args.models.split(",") if args.models != p.get_default("models") else ["bunny"]
        return stage_cpu(models, args.runs, args.tree, args.direction, args.layer_height)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_supports-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"load average at start: {Path('/proc/loadavg').read_text().strip()}")
    head = (f"{'model':<11} {'direction':<9} {'vector':<26} {'h':>5} {'slicerd mm3':>11} "
            f"{'prusa mm3':>10} {'ratio':>6} {'unsup ours':>10} {'unsup prusa':>11} "
            f"{'ours s':>7} {'prusa s':>7} {'sup/tp s':>10}  load")
    print(head)
    for name in args.models.split(","):
        for label in args.directions.split(","):
            if label == "default":
                direction = optimizer_direction(MODELS / f"{name}.stl")
            elif label == "z":
                direction = (0.0, 0.0, 1.0)
            else:
                direction = TWEAKER[name]
            r = bench(name, label, direction, out, args.volume_only)
            ratio = r["ours_mm3"] / r["prusa_mm3"] if r["prusa_mm3"] > 0 else float("nan")
            vec = "(" + ", ".join(f"{v:+.3f}" for v in direction) + ")"
            print(f"{name:<11} {label:<9} {vec:<26} {r['h']:>5.2f} {r['ours_mm3']:>11.0f} "
                  f"{r['prusa_mm3']:>10.0f} {ratio:>6.2f} {r['ours_unsupported']:>9.3f}% "
                  f"{r['prusa_unsupported']:>10.3f}% {r['ours_s']:>7.1f} {r['prusa_s']:>7.1f} "
                  f"{r['supports_s']:>4.1f}/{r['toolpaths_s']:<4.1f}  {r['load']}", flush=True)
    print(f"PrusaSlicer's volumes the issue quotes at Tweaker-3's directions: "
          + ", ".join(f"{k} {v:,} mm3" for k, v in QUOTED_PRUSA_MM3.items()))
    print(f"load average at end: {Path('/proc/loadavg').read_text().strip()}; G-code in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Whole-process slicing time: slicerd vs PrusaSlicer on the same model and settings.

    python benchmarks/bench_gcode.py [--model tests/models/bunny.stl] [--runs 3]
                                     [--no-optimizer-run] [--stages] [--tree DIR]
    python benchmarks/bench_gcode.py --paths [--models bunny fandisk rocker-arm]
    python benchmarks/bench_gcode.py --paths --support [--models bunny rocker-arm teapot]
    python benchmarks/bench_gcode.py --measure [--model ...] [--tree /work/main]
    python benchmarks/bench_gcode.py --timeline [--model ...] [--runs 1] [--tree DIR]

Times two ``slicerd slice`` processes (start-up, load, slice, supports,
toolpaths, G-code, and the measured volume error alongside) next to the anchor,
``prusa-slicer --export-gcode --layer-height 0.2`` (Debian package
``prusa-slicer``) with equal walls, skins, infill, widths and skirt:

* ``slicerd slice MODEL --no-optimize --layer-height 0.2 -o OUT.gcode``
  (issue 17's target of 0.5 x PrusaSlicer's wall time is withdrawn: GEOS dominates);
* ``slicerd slice MODEL --layer-height 0.2 -o OUT.gcode``: the optimizer picks
  the build direction.

The figure kept is the floor: the whole bunny at equal work (``prusa-slicer +support``
below) at or under 1.0 x PrusaSlicer's wall time (:data:`EQUAL_WORK_FLOOR`).

A second anchor, ``prusa-slicer +support``, adds what slicerd's default profile gives the
bunny and PrusaSlicer's command line does not: support under the overhangs (threshold 40 deg
from horizontal = slicerd's 50 from vertical, equal gaps, pitch and interface) and a 5 mm brim
instead of the skirt. Its ratios are printed next to the issue's; ``--no-support-anchor``
leaves it out.

The commands run interleaved, ``--runs`` rounds, so all see the same
machine load; every run prints its wall time and CPU time (user + sys, children
included: on a busy machine the wall time follows it) with the load average at its start,
then the medians and the ratios. ``--stages`` adds one ``--json`` run of each
slicerd command and prints its per-stage seconds. ``--tree DIR`` adds the
``--no-optimize`` command run from another checkout (``PYTHONPATH=DIR``) to the
rounds, for a before/after in the same run. For reference both
programs' own print-time estimates and filament are printed.

``--paths --support [--models bunny rocker-arm teapot]``: the same with supports on in both
(slicerd ``support.enabled=on``, PrusaSlicer ``--support-material`` with the support options
of the second anchor, both with a skirt).

``--paths``: the G-code economy instead of the time. Each model is sliced once
by both at 0.2 mm with equal settings (slicerd with supports off and a skirt,
as PrusaSlicer's command line has them), and both G-codes are read by the same
parser (tests/gcode_analyser.py ``travel_stats``): travels (runs of moves
without extrusion between two extrusions), their length, retractions, and the
print-time estimates; the load average is printed before and after.

``--measure``: the measured volume error alone (``gcode.slicer.measure_volume_error``,
the model as it stands at 0.2 mm, ``slicer.measure_samples`` per layer): its CPU and
wall seconds in a fresh process, and with ``--tree DIR`` the same in another
checkout, interleaved, ``--runs`` rounds, with the load average of each run.

``--timeline``: how many cores the ``--no-optimize`` command keeps busy, stage by stage.
The command runs in a fresh process with its stage functions wrapped to print a
timestamp as each begins and ends (the wrappers change nothing else); this process
samples every 30 ms the CPU time of that process, of its children (live ones, and
those it reaped) and of the whole machine (``/proc``), and prints per stage its wall
seconds and cores busy, then the run in 0.25 s bins. A stage at about 1 core on a
2-core machine leaves the other idle: wall time the CPU does not need.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "tests" / "models"
DEFAULT_MODEL = MODELS / "bunny.stl"
PATH_MODELS = ("bunny", "fandisk", "rocker-arm")
# PrusaSlicer's command line prints no support and a skirt: slicerd the same
SLICERD_EQUAL = ["--set", "support.enabled=off", "--set", "toolpaths.adhesion=skirt"]
# --paths --support: support under every overhang in both, a skirt in both
SLICERD_SUPPORT = ["--set", "support.enabled=on", "--set", "toolpaths.adhesion=skirt"]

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
    # cooling (gcode/cooling.py): PrusaSlicer's rule with slicerd's defaults
    "--cooling", "--slowdown-below-layer-time", "10", "--min-print-speed", "15",
    "--fan-below-layer-time", "60", "--min-fan-speed", "100", "--max-fan-speed", "100",
    "--bridge-fan-speed", "100", "--disable-fan-first-layers", "1", "--fan-always-on",
]
# slicerd's default profile also supports the bunny (support.enabled auto) and gives it a 5 mm
# brim (toolpaths.adhesion auto): the same for PrusaSlicer, for a second, equal-work anchor.
# support.angle_deg 50 from vertical is PrusaSlicer's threshold 40 from horizontal; its
# interface spacing is the gap between lines (slicerd's 0.7 mm line pitch less the 0.45 width).
PRUSA_SUPPORT_OPTIONS = [
    "--support-material", "--support-material-threshold", "40",
    "--support-material-contact-distance", "0.2", "--support-material-xy-spacing", "0.7",
    "--support-material-spacing", "2.5", "--support-material-interface-layers", "3",
    "--support-material-interface-spacing", "0.25", "--brim-width", "5", "--skirts", "0",
]

EQUAL_WORK_FLOOR = 1.0      # slicerd / PrusaSlicer +support, wall time: the floor to keep


def run_timed(cmd: list[str]) -> float:
    seconds, _ = run_timed_cpu(cmd)
    return seconds


def tree_env(tree: Path = REPO) -> dict:
    """The environment of a slicerd command from checkout ``tree``: its package first."""
    return dict(os.environ, PYTHONPATH=str(tree.resolve()))


def run_in_tree(cmd: list[str], env: dict | None) -> subprocess.CompletedProcess:
    """``cmd`` with ``env`` (default: this checkout's), from the directory of the checkout its
    ``PYTHONPATH`` names: ``python -m`` puts the working directory first on the path, so run
    from another checkout it would import that one's package instead."""
    env = env if env is not None else tree_env()
    return subprocess.run(cmd, capture_output=True, text=True, env=env,
                          cwd=env["PYTHONPATH"].split(os.pathsep)[0])


def run_timed_cpu(cmd: list[str], env: dict | None = None) -> tuple[float, float]:
    """(wall seconds, CPU seconds: user + sys of the process and its children)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = run_in_tree(cmd, env)
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        sys.exit(f"bench_gcode: {' '.join(cmd[:3])} ... failed ({proc.returncode}):\n"
                 f"{proc.stderr[-2000:]}")
    return seconds, cpu


def summary(path: Path) -> str:
    text = path.read_text(errors="replace")
    est = re.search(r"estimated printing time \(normal mode\) = (.+)", text)
    fil = re.search(r"filament used \[mm\] = ([0-9.]+)", text)
    return (f"estimated print {est.group(1).strip() if est else '?'}, "
            f"filament {float(fil.group(1)) / 1000 if fil else float('nan'):.2f} m, "
            f"{text.count(chr(10))} lines")


def load_average() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f}"


def estimated_s(text: str) -> float:
    """PrusaSlicer's ``; estimated printing time (normal mode) = 1h 2m 3s`` line, in seconds."""
    m = re.search(r"estimated printing time \(normal mode\) = (.+)", text)
    if not m:
        return float("nan")
    units = {"d": 86400, "h": 3600, "m": 60, "s": 1}
    return float(sum(int(n) * units[u] for n, u in re.findall(r"(\d+)([dhms])", m.group(1))))


def paths(models: list[str], base: list[str], prusa: str, support: bool = False) -> int:
    """Travels, travel length, retractions and estimated print time, side by side
    (``support``: with supports on in both)."""
    sys.path.insert(0, str(REPO / "tests"))
    from gcode_analyser import travel_stats
    ours_options = SLICERD_SUPPORT if support else SLICERD_EQUAL
    theirs_options = PRUSA_OPTIONS + (PRUSA_SUPPORT_OPTIONS[:PRUSA_SUPPORT_OPTIONS.index(
        "--brim-width")] if support else [])
    print(load_average())
    print("layer height 0.2 mm, 2 walls, 20 % grid infill, 4 top / 3 bottom (>= 0.7 mm), "
          "skirt, " + ("support on in both (slicerd support.enabled=on, PrusaSlicer "
                       "--support-material, equal gaps, pitch and interface)" if support
                       else "no support"))
    print(f"{'model':12s} {'slicer':13s} {'travels':>8s} {'length m':>9s} {'retractions':>12s} "
          f"{'est. print':>11s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in models:
            model = MODELS / f"{name}.stl"
            if not model.exists():
                sys.exit(f"bench_gcode: {model}: no such model")
            ours_out, theirs_out = Path(tmp) / f"{name}-slicerd.gcode", Path(tmp) / f"{name}-prusa.gcode"
            run_timed(base + ["slice", str(model), "--no-optimize", "--layer-height", "0.2",
                              *ours_options, "-o", str(ours_out)])
            run_timed([prusa, "--export-gcode", *theirs_options, "-o", str(theirs_out),
                       str(model)])
            rows = []
            for who, out in (("slicerd", ours_out), ("prusa-slicer", theirs_out)):
                text = out.read_text(errors="replace")
                t = travel_stats(text)
                rows.append((t, estimated_s(text)))
                print(f"{name:12s} {who:13s} {t.travels:8d} {t.travel_mm / 1000:9.1f} "
                      f"{t.retractions:12d} {rows[-1][1] / 3600:10.2f}h")
            (a, ta), (b, tb) = rows
            print(f"{name:12s} {'ratio':13s} {a.travels / b.travels:8.2f} "
                  f"{a.travel_mm / b.travel_mm:9.2f} {a.retractions / max(b.retractions, 1):12.2f} "
                  f"{ta / tb:11.2f}   (slicerd / PrusaSlicer, target <= 1)")
    print(load_average())
    return 0


# The model sys.argv[1] as it stands, sliced at 0.2 mm with the default profile, in a fresh
# process (``config``, ``placed``, ``sliced``): the start of a snippet that times one stage.
SLICED_PRELUDE = """
import os, sys, time
from daemon.config import load_config
from gcode.mesh import load_mesh
from gcode.optimizer import evaluate_fixed
from gcode.slicer import place_mesh, plan_for, slice_mesh, solid_for_slicing
config = load_config()
mesh = load_mesh(sys.argv[1], config.mesh)
o = evaluate_fixed(mesh, (0.0, 0.0, 1.0), 0.2, config.objective, config.printer)
placed = place_mesh(solid_for_slicing(mesh, config.slicer), o.direction, config.printer)
sliced = slice_mesh(placed, plan_for(placed, 0.2, config.printer, config.slicer), config.slicer)
"""

MEASURE_SNIPPET = SLICED_PRELUDE + """
from gcode.slicer import measure_volume_error
c, w = time.process_time(), time.perf_counter()
v = measure_volume_error(placed, sliced, config.slicer.measure_samples, config.slicer)
print(v, time.process_time() - c, time.perf_counter() - w, len(sliced.layers))
"""


def measure(model: Path, runs: int, other: Path | None) -> int:
    """The measured volume error's seconds in this checkout (and ``other``), interleaved."""
    trees = {"this tree": REPO} | ({f"{other}": other.resolve()} if other is not None else {})
    print(f"{load_average()} at the start; measured volume error of {model.name} at 0.2 mm")
    for r in range(runs):
        for name, tree in trees.items():
            load = load_average()
            env = dict(os.environ, PYTHONPATH=str(tree))
            proc = subprocess.run([sys.executable, "-c", MEASURE_SNIPPET, str(model)], env=env,
                                  capture_output=True, text=True, cwd=tree)
            if proc.returncode != 0:
                sys.exit(f"bench_gcode: --measure in {tree} failed:\n{proc.stderr[-2000:]}")
            value, cpu, wall, layers = proc.stdout.split()[-4:]
            print(f"  run {r + 1} {name:22s} {float(value):10.3f} mm3 ({layers} layers)  "
                  f"CPU {float(cpu):6.2f} s, wall {float(wall):6.2f} s   ({load})", flush=True)
    print(f"{load_average()} at the end")
    return 0


# The --no-optimize command in this process, its stages marked: "@@ MONOTONIC begin|end NAME".
TIMELINE_SNIPPET = """
import sys, time
def mark(what): print(f"@@ {time.monotonic():.6f} {what}", flush=True)
mark("begin imports")
import importlib, daemon.cli, daemon.cli.slice, gcode.pipeline, gcode.parallel
mark("end imports")
def wrapped(fn, name, generator=False):
    def call(*a, **k):
        mark("begin " + name)
        try:
            return fn(*a, **k)
        finally:
            mark("end " + name)
    def gen(*a, **k):
        task = getattr(a[0], "__qualname__", "?").replace(".<locals>", "").split(".")
        label = name + ":" + "/".join(t for t in task[-2:] if t != "<lambda>")
        mark("begin " + label)
        try:
            yield from fn(*a, **k)
        finally:
            mark("end " + label)
    return gen if generator else call
for mod, names in (("daemon.cli.slice", "load_mesh _orient place_mesh plan_for slice_mesh"),
                   ("gcode.pipeline", "start_measuring start_pictures prepare_pictures plan_supports "
                    "generate_toolpaths build_program estimate_times render_gcode_pieces "
                    "write_pieces")):
    m = importlib.import_module(mod)
    for name in names.split():
        if hasattr(m, name):        # another tree may lack one
            setattr(m, name, wrapped(getattr(m, name), name))
gcode.parallel.layer_map = wrapped(gcode.parallel.layer_map, "layer_map", generator=True)
result = gcode.parallel.Background.result
def waited(self):
    mark("begin wait")
    try:
        return result(self)
    finally:
        mark("end wait")
gcode.parallel.Background.result = waited
child = gcode.parallel.Background._child
def in_child(self, *a):
    task = getattr(self._task, "__qualname__", "?").split(".")[0]
    mark("begin child:" + task)
    try:
        child(self, *a)
    finally:
        mark("end child:" + task)
gcode.parallel.Background._child = in_child
daemon.cli.main(sys.argv[1:])
mark("begin exit")
"""

SAMPLE_S = 0.03           # between two samples of /proc (each costs ~2 ms of this process)
TOP_STAGES = ("imports", "exit", "load_mesh", "_orient", "place_mesh", "plan_for", "slice_mesh",
              "plan_supports", "generate_toolpaths", "build_program", "estimate_times",
              "render_gcode_pieces", "write_pieces")


def _proc_times() -> dict[int, tuple[int, int, int]]:
    """pid -> (parent pid, own CPU ticks, reaped children's CPU ticks), every process."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        # after the command: state ppid ... utime(12) stime(13) cutime(14) cstime(15)
        out[int(entry)] = (int(fields[1]), int(fields[11]) + int(fields[12]),
                           int(fields[13]) + int(fields[14]))
    return out


def _tree_ticks(root: int) -> tuple[int, int]:
    """(CPU ticks of ``root`` itself, of all its descendants: live, and reaped)."""
    procs = _proc_times()
    if root not in procs:
        return -1, -1
    kids: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in procs.items():
        kids.setdefault(ppid, []).append(pid)
    own = procs[root][1]
    children, todo = procs[root][2], list(kids.get(root, ()))
    while todo:
        pid = todo.pop()
        children += procs[pid][1] + procs[pid][2]
        todo.extend(kids.get(pid, ()))
    return own, children


def _machine_ticks() -> int:
    with open("/proc/stat") as f:
        cpu = f.readline().split()[1:]
    return sum(int(x) for x in cpu[:8]) - int(cpu[3]) - int(cpu[4])   # all but idle, iowait


def timeline(model: Path, tree: Path, bin_s: float = 0.25) -> int:
    """One --no-optimize run's cores busy per stage (see the module docstring)."""
    tick = os.sysconf("SC_CLK_TCK")
    with tempfile.TemporaryDirectory() as tmp:
        args = ["slice", str(model), "--no-optimize", "--layer-height", "0.2", "-o",
                str(Path(tmp) / "timeline.gcode")]
        load = load_average()
        env = tree_env(tree)
        start = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-c", TIMELINE_SNIPPET, *args], env=env,
                                cwd=env["PYTHONPATH"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        samples = []            # (monotonic, own ticks, children ticks, machine ticks)
        while proc.poll() is None:
            own, children = _tree_ticks(proc.pid)
            if own >= 0:
                samples.append((time.monotonic(), own, children, _machine_ticks()))
            time.sleep(SAMPLE_S)
        out, err = proc.communicate()
    if proc.returncode != 0:
        sys.exit(f"bench_gcode: --timeline failed ({proc.returncode}):\n{err[-2000:]}")
    marks = [(float(t) - start, what, name) for t, what, name in
             (line.split(maxsplit=3)[1:] for line in out.splitlines() if line.startswith("@@ "))]
    t = np.array([s[0] - start for s in samples])
    cum = np.array([s[1:] for s in samples], dtype=np.float64) / tick

    def cores(a: float, b: float) -> np.ndarray:
        """Mean cores busy over [a, b]: this process, its children, the machine."""
        x = np.array([np.interp(b, t, cum[:, k]) - np.interp(a, t, cum[:, k]) for k in range(3)])
        return x / max(b - a, 1e-9)

    opened: dict[str, float] = {}
    rows = []
    for when, what, name in marks:
        if what == "begin":
            opened[name] = when
        elif name in opened:
            rows.append((opened.pop(name), when, name))
    end = t[-1] if len(t) else 0.0
    rows.extend((when, end, name) for name, when in opened.items())   # to the process's end
    rows.sort()
    print(f"timeline of slicerd slice {model.name} --no-optimize --layer-height 0.2, tree "
          f"{tree}: {len(samples)} samples ({load} at the start)")
    print(f"{'stage':44s} {'from s':>7s} {'wall s':>7s}  cores busy: {'slicerd':>7s} "
          f"{'main':>5s} {'children':>8s} {'machine':>7s}")
    for a, b, name in [(0.0, rows[0][0] if rows else end, "(interpreter start)")] + rows:
        top = name in TOP_STAGES
        c = cores(a, b)
        label = name if top else "  " + name
        print(f"{label[:44]:44s} {a:7.2f} {b - a:7.2f}  {'':11s} {c[0] + c[1]:7.2f} {c[0]:5.2f} "
              f"{c[1]:8.2f} {c[2]:7.2f}")
    total = cores(0.0, end)
    print(f"{'whole run':44s} {0.0:7.2f} {end:7.2f}  {'':11s} {total[0] + total[1]:7.2f} "
          f"{total[0]:5.2f} {total[1]:8.2f} {total[2]:7.2f}")
    print(f"bins of {bin_s:g} s: from s, cores busy (slicerd = main + children; machine), stage")
    idle = others = 0.0
    for a in np.arange(0.0, end, bin_s):
        b = min(a + bin_s, end)
        c = cores(a, b)
        stage = next((n for x, y, n in reversed(rows) if x <= (a + b) / 2 < y and
                      n in TOP_STAGES), "")
        inner = next((n for x, y, n in reversed(rows) if x <= (a + b) / 2 < y and
                      n not in TOP_STAGES), "")
        ncpu = os.cpu_count() or 1
        idle += max(0.0, min(ncpu, 2) - (c[0] + c[1])) * (b - a)
        others += max(0.0, c[2] - (c[0] + c[1])) * (b - a)
        bar = "#" * int(round(4 * (c[0] + c[1])))
        print(f"  {a:6.2f} {c[0] + c[1]:5.2f} = {c[0]:4.2f} + {c[1]:4.2f}  machine {c[2]:4.2f}  "
              f"{bar:9s} {stage} {inner}")
    print(f"core-seconds of 2 cores slicerd did not use: {idle:.2f} s in {end:.2f} s; other "
          f"processes (this sampler among them) used {others:.2f} ({load_average()} at the end)")
    return 0


def slicerd_base() -> list[str]:
    """The slicerd command: this checkout's package (PYTHONPATH wins over an install)."""
    return [sys.executable, "-m", "daemon.cli"]


def stage_seconds(cmd: list[str], env: dict | None = None) -> str:
    """One ``--json`` run of a slicerd command: its per-stage seconds, as one line."""
    proc = run_in_tree(cmd + ["--json"], env)
    if proc.returncode != 0:
        sys.exit(f"bench_gcode: {' '.join(cmd[:4])} ... --json failed:\n{proc.stderr[-2000:]}")
    sec = json.loads(proc.stdout)["seconds"]
    keys = ("load", "optimize", "plan", "slice", "supports", "toolpaths", "write", "measure",
            "total")
    return ", ".join(f"{k} {sec[k]:.2f}" for k in keys if k in sec) + " s"


def wall_times(cmds: dict[str, list[str]], runs: int,
               envs: dict[str, dict] | None = None) -> dict[str, list[tuple[float, str]]]:
    """Each command ``runs`` times, interleaved: name -> [(seconds, load average at start)]."""
    times: dict[str, list[tuple[float, str]]] = {name: [] for name in cmds}
    for r in range(runs):
        for name, cmd in cmds.items():
            load = load_average()
            seconds, cpu = run_timed_cpu(cmd, (envs or {}).get(name))
            times[name].append((seconds, load))
            print(f"  run {r + 1} {name:22s} {seconds:6.2f} s, CPU {cpu:6.2f} s   ({load})",
                  flush=True)
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--paths", action="store_true",
                    help="travels, travel length and retractions instead of the time")
    ap.add_argument("--support", action="store_true",
                    help="with --paths: supports on in both (the issue's support economy)")
    ap.add_argument("--models", nargs="+", default=list(PATH_MODELS),
                    help="with --paths: names in tests/models")
    ap.add_argument("--no-optimizer-run", action="store_true",
                    help="time only the --no-optimize command (and PrusaSlicer)")
    ap.add_argument("--measure", action="store_true",
                    help="time the measured volume error alone (with --tree: in another "
                         "checkout too)")
    ap.add_argument("--tree", type=Path, default=None, metavar="DIR",
                    help="another checkout to time beside this one (with --measure, or "
                         "its --no-optimize run beside the others)")
    ap.add_argument("--no-support-anchor", action="store_true",
                    help="skip the second anchor, PrusaSlicer with support and a brim as "
                         "slicerd's defaults give the bunny")
    ap.add_argument("--timeline", action="store_true",
                    help="cores busy per stage of one --no-optimize run (sampled from /proc); "
                         "--tree DIR: of that checkout instead")
    ap.add_argument("--stages", action="store_true",
                    help="also print one --json run's per-stage seconds for each slicerd command")
    args = ap.parse_args()
    if args.paths:
        prusa = shutil.which("prusa-slicer")
        if prusa is None:
            sys.exit("bench_gcode: prusa-slicer not found (apt-get install -y prusa-slicer)")
        return paths(args.models, slicerd_base(), prusa, args.support)
    args.model = args.model.resolve()
    if not args.model.exists():
        sys.exit(f"bench_gcode: {args.model}: no such model")
    if args.measure:
        return measure(args.model, args.runs, args.tree)
    if args.timeline:
        for _ in range(args.runs if args.runs != ap.get_default("runs") else 1):
            timeline(args.model, (args.tree or REPO).resolve())
        return 0
    prusa = shutil.which("prusa-slicer")
    if prusa is None:
        sys.exit("bench_gcode: prusa-slicer not found (apt-get install -y prusa-slicer)")
    base = slicerd_base()
    print(f"{load_average()} at the start; {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        outs = {"slicerd --no-optimize": Path(tmp) / "slicerd.gcode",
                "slicerd (optimizer)": Path(tmp) / "slicerd-gso.gcode",
                "prusa-slicer": Path(tmp) / "prusa.gcode",
                "prusa-slicer +support": Path(tmp) / "prusa-support.gcode"}
        cmds = {
            "slicerd --no-optimize": base + ["slice", str(args.model), "--no-optimize",
                                             "--layer-height", "0.2", "-o",
                                             str(outs["slicerd --no-optimize"])],
            "slicerd (optimizer)": base + ["slice", str(args.model), "--layer-height", "0.2",
                                           "-o", str(outs["slicerd (optimizer)"])],
            "prusa-slicer": [prusa, "--export-gcode", *PRUSA_OPTIONS, "-o",
                             str(outs["prusa-slicer"]), str(args.model)],
            "prusa-slicer +support": [prusa, "--export-gcode", *PRUSA_OPTIONS,
                                      *PRUSA_SUPPORT_OPTIONS, "-o",
                                      str(outs["prusa-slicer +support"]), str(args.model)],
        }
        if args.no_optimizer_run:
            del cmds["slicerd (optimizer)"]
        if args.no_support_anchor:
            del cmds["prusa-slicer +support"]
        envs = {}
        if args.tree is not None:       # the same --no-optimize command from another checkout
            other = f"--no-optimize [{args.tree.name}]"
            outs[other] = Path(tmp) / "other.gcode"
            cmds[other] = cmds["slicerd --no-optimize"][:-1] + [str(outs[other])]
            envs[other] = tree_env(args.tree)
        times = wall_times(cmds, args.runs, envs)
        median = {name: statistics.median(t for t, _ in runs) for name, runs in times.items()}
        print(f"model        {args.model.name}, layer height 0.2 mm, 2 walls, 20 % grid infill, "
              f"4 top / 3 bottom (>= 0.7 mm), skirt; median of {args.runs} interleaved runs")
        for name, runs in times.items():
            print(f"{name:22s} {median[name]:6.2f} s   runs "
                  f"{', '.join(f'{t:.2f}' for t, _ in runs)}   ({summary(outs[name])})")
        theirs = median["prusa-slicer"]
        # The floor (the project's brief): with equal work, support and a brim too, at or under
        # PrusaSlicer's wall time. Issue 17's 0.5 x / 0.6 x of its support-less run is withdrawn.
        for name in ("slicerd --no-optimize", "slicerd (optimizer)"):
            if name in median:
                print(f"ratio {name:16s} {median[name] / theirs:.2f} x PrusaSlicer's wall time "
                      "(its command line: no support, a skirt)")
                if "prusa-slicer +support" in median:
                    ratio = median[name] / median["prusa-slicer +support"]
                    print(f"      {'':16s} {ratio:.2f} x PrusaSlicer's with equal work (support and "
                          f"brim too; floor <= {EQUAL_WORK_FLOOR}: {'held' if ratio <= EQUAL_WORK_FLOOR else 'NOT held'})")
        for other in envs:
            print(f"ratio this tree / {other}: {median['slicerd --no-optimize'] / median[other]:.2f}"
                  f" (wall, --no-optimize)")
        print(f"{load_average()} at the end")
        if args.stages:
            for name, cmd in cmds.items():
                if name.startswith("slicerd"):
                    print(f"stages {name:16s} {stage_seconds(cmd)}   ({load_average()})")
                elif name in envs:
                    print(f"stages {name:16s} {stage_seconds(cmd, envs[name])}   "
                          f"({load_average()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

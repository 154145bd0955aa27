"""Imported vendor presets against PrusaSlicer 2.5 itself (issue 28).

For each printer preset (with a PLA filament and a 0.2 mm print preset of its vendor):
``slicerd profile import`` and ``slicerd profile flatten``; then ``slicerd slice`` with the
imported profile and ``prusa-slicer --load FLAT.ini --export-gcode`` of the same model, as
it stands (no re-orientation: both at 0.2 mm), at 100 % infill; the bunny with supports on
in both. From the two G-code files alone it prints:

- start / end: whether the expanded start and end G-code (comments, blank lines and M73 aside)
  stand in both files as one block each;
- temperatures, fan and retraction: the sets of M104/M109/M140/M190 targets, M106 speeds and
  retraction moves (length, speed), equal or not;
- the part's centre (extrusions of the layers, skirt and brim aside) in each, and whether
  slicerd's part is inside the bed;
- the estimated print time and the filament (the headers' figures), slicerd / PrusaSlicer;
- the shortest layer time of slicerd's G-code (each move's length over its feed rate), the
  preset's slowdown_below_layer_time, and whether every layer lasts it or runs every
  extrusion but bridges at min_print_speed.

    python benchmarks/bench_profiles.py [--models xyz-cube bunny] [--only N]

It runs about a minute per preset on one core (PrusaSlicer and slicerd each slice).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gcode.placeholders import expand, layer_variables, print_variables, template_config  # noqa: E402

PRESETS = [
    ("PrusaResearch", "Original Prusa i3 MK3S & MK3S+", "Prusament PLA", "0.20mm QUALITY @MK3"),
    ("PrusaResearch", "Original Prusa MINI & MINI+", "Prusament PLA", "0.20mm QUALITY @MINI"),
    ("Creality", "Creality Ender-3 (0.4 mm nozzle)", "Generic PLA @CREALITY",
     "0.20 mm NORMAL (0.4 mm nozzle) @CREALITY"),
    ("Creality", "Creality Ender-3 V2 (0.4 mm nozzle)", "Generic PLA @CREALITY",
     "0.20 mm NORMAL (0.4 mm nozzle) @CREALITY"),
    ("Voron", "Voron_v2_300 0.4 nozzle", "Basic PLA @VORON", "0.2mm 0.4nozzle V2"),
    # (Artillery's "0.20mm NORMAL @Artillery" is refused by prusa-slicer 2.5's command line
    # itself: its first_layer_height 150% "can't be greater than nozzle diameter")
    ("Anycubic", "Anycubic i3 Mega S", "Generic PLA @MEGA", "0.20mm QUALITY @MEGA"),
]
MODELS = {"xyz-cube": REPO / "tests" / "models" / "xyz-cube.stl",
          "bunny": REPO / "tests" / "models" / "bunny.stl"}


def code_lines(text: str) -> list[str]:
    """The G-code's commands, comments, blank lines and M73 aside (PrusaSlicer's
    post-processor puts its M73 progress lines where the minutes pass, inside the start
    G-code too)."""
    out = []
    for line in text.splitlines():
        code = line.split(";", 1)[0].strip()
        if code and not code.startswith("M73"):
            out.append(re.sub(r"\s+", " ", code))
    return out


def contains_block(haystack: list[str], block: list[str]) -> bool:
    if not block:
        return True
    n = len(block)
    return any(haystack[i:i + n] == block for i in range(len(haystack) - n + 1))


def header_seconds(text: str) -> float:
    m = re.search(r"estimated printing time \(normal mode\) = ([^\n]+)", text)
    total = 0.0
    for value, unit in re.findall(r"(\d+)([dhms])", m.group(1)):
        total += int(value) * {"d": 86400, "h": 3600, "m": 60, "s": 1}[unit]
    return total


def header_filament_mm(text: str) -> float:
    return float(re.search(r"filament used \[mm\] = ([\d.]+)", text).group(1))


def commands(text: str):
    """(temperatures, fan speeds, retractions, part centre, part bbox, (layer times, each
    layer's fastest extrusion but bridges))."""
    temps, fans, retracts = set(), set(), set()
    x = y = z = 0.0
    e_rel = False
    feed = 1500.0
    kind = ""
    in_layers = False
    xs, ys = [], []
    layer_times: list[float] = []
    layer_fastest: list[float] = []     # each layer's fastest extrusion (bridges aside), mm/s
    pulled = 0.0
    for raw in text.splitlines():
        if raw.startswith(";TYPE:"):
            kind = raw[6:].lower()
            if kind == "custom" and in_layers and xs:
                in_layers = False
            continue
        if raw.startswith(";LAYER_CHANGE"):
            in_layers = True
            layer_times.append(0.0)
            layer_fastest.append(0.0)
            continue
        code = raw.split(";", 1)[0].strip()
        if not code:
            continue
        words = code.split()
        cmd, args = words[0], {w[0]: w[1:] for w in words[1:] if w}
        if cmd in ("M104", "M109", "M140", "M190") and "S" in args:
            temps.add((cmd, float(args["S"])))
        elif cmd == "M106":
            fans.add(float(args.get("S", 255)))
        elif cmd == "M107":
            fans.add(0.0)
        elif cmd == "M83":
            e_rel = True
        elif cmd in ("G0", "G1"):
            if "F" in args:
                feed = float(args["F"])
            nx = float(args["X"]) if "X" in args else x
            ny = float(args["Y"]) if "Y" in args else y
            nz = float(args["Z"]) if "Z" in args else z
            e = float(args["E"]) if "E" in args else 0.0
            if e < 0 and e_rel:         # a retraction, split over moves (a wipe) or not
                pulled += -e
            elif e > 0 and pulled:
                retracts.add(round(pulled, 2))
                pulled = 0.0
            dist = math.dist((x, y, z), (nx, ny, nz))
            if in_layers and layer_times and feed > 0:
                layer_times[-1] += (dist if dist > 0 else abs(e)) / (feed / 60)
            if in_layers and layer_times and e > 0 and dist > 0 and "bridge" not in kind:
                layer_fastest[-1] = max(layer_fastest[-1], feed / 60)
            if in_layers and e > 0 and dist > 0 and "skirt" not in kind and "brim" not in kind:
                xs.append(nx)
                ys.append(ny)
            x, y, z = nx, ny, nz
    centre = ((min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2) if xs else (math.nan, math.nan)
    bbox = (min(xs), min(ys), max(xs), max(ys)) if xs else None
    return temps, fans, retracts, centre, bbox, (layer_times, layer_fastest)


def run(cmd, **kw):
    done = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))[:200]}: {done.stderr[-500:]}")
    return done


def one(folder: Path, bundle, printer, filament, print_name, model: str):
    import yaml
    select = ["--bundle", bundle, "--printer", printer, "--filament", filament,
              "--print", print_name]
    slug = re.sub(r"[^A-Za-z0-9]+", "-", printer).strip("-")
    profile, flat = folder / f"{slug}.yaml", folder / f"{slug}.ini"
    run([sys.executable, "-m", "daemon.cli", "profile", "import", *select, "-o", str(profile)],
        cwd=REPO)
    run([sys.executable, "-m", "daemon.cli", "profile", "flatten", *select, "-o", str(flat)],
        cwd=REPO)
    data = yaml.safe_load(profile.read_text())
    unmapped = int(re.search(r"keys not mapped \((\d+)\)", profile.read_text()).group(1))
    ours, theirs = folder / f"{slug}-{model}.gcode", folder / f"{slug}-{model}-ps.gcode"
    support = model == "bunny"
    sets = ["--set", "toolpaths.infill_percent=100"]
    if support:
        sets += ["--set", "support.enabled=on"]
    run([sys.executable, "-m", "daemon.cli", "slice", str(MODELS[model]), "--config",
         str(profile), "--no-optimize", "--layer-height", "0.2", *sets, "-o", str(ours),
         "--quiet"], cwd=REPO)
    ps = ["prusa-slicer", "--load", str(flat), "--fill-density", "100%", "--fill-pattern",
          "rectilinear"]
    if support:
        ps += ["--support-material"]
    run([*ps, "--export-gcode", str(MODELS[model]), "-o", str(theirs)],
        env={**os.environ, "HOME": str(folder)})
    a, b = ours.read_text(), theirs.read_text()
    ta, fa, ra, ca, boxa, (times, fastest) = commands(a)
    tb, fb, rb, cb, _, _ = commands(b)
    g = data["gcode"]
    target, floor = g.get("min_layer_time_s", 0.0), g.get("min_print_speed_mm_s", 10.0)
    values = dict(template_config(tuple(g["template_values"])))
    ox = data["printer"].get("bed_origin_x_mm", 0.0)
    oy = data["printer"].get("bed_origin_y_mm", 0.0)
    bed_x, bed_y = ox + data["printer"]["bed_x_mm"], oy + data["printer"]["bed_y_mm"]
    values.update(print_variables(bed_min_xy=(ox, oy), bed_max_xy=(bed_x, bed_y),
                                  first_layer_min_xy=(0, 0), first_layer_max_xy=(1, 1),
                                  layer_count=1, input_filename=MODELS[model].name))
    values.update(layer_variables(0, 0.2, 0.2))
    start = code_lines(expand(g["start_gcode"], values.get))
    start_ok = contains_block(code_lines(a), start) and contains_block(code_lines(b), start)
    end_lines = [l for l in code_lines(expand(g["end_gcode"], values.get)) if "Z" not in l]
    end_ok = all(l in code_lines(b)[-len(end_lines) - 40:] for l in end_lines) and \
        all(l in code_lines(a)[-len(end_lines) - 40:] for l in end_lines)
    inside = boxa is not None and ox <= boxa[0] and oy <= boxa[1] and boxa[2] <= bed_x \
        and boxa[3] <= bed_y
    return {
        "preset": f"{bundle} / {printer}", "model": model,
        "start": start_ok, "end": end_ok, "temps": ta == tb, "fan": fa == fb,
        "retract": ra == rb, "fan_ours": sorted(fa), "fan_ps": sorted(fb), "retract_ours": sorted(ra), "retract_ps": sorted(rb),
        "centre": f"({ca[0]:.1f}, {ca[1]:.1f}) vs ({cb[0]:.1f}, {cb[1]:.1f})", "inside": inside,
        "time": header_seconds(a) / header_seconds(b),
        "filament": header_filament_mm(a) / header_filament_mm(b),
        "shortest_layer_s": min(times[1:] or times) if times else math.nan,
        "slowdown_s": target,
        # every layer lasts the preset's slowdown_below_layer_time, or runs every extrusion
        # (bridges aside) at min_print_speed at most; 1 % for the F rounding
        "cooling": all(t >= target * 0.99 or v <= floor + 0.05
                       for t, v in zip(times, fastest)),
        "unmapped": unmapped,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["xyz-cube", "bunny"],
                        choices=sorted(MODELS))
    parser.add_argument("--only", type=int, default=len(PRESETS), help="the first N presets")
    args = parser.parse_args(argv)
    print(f"{'preset':58} {'model':8} start end temps fan retract inside  time   filament "
          f"min-layer-s (slowdown) cooling unmapped  centre (slicerd vs PrusaSlicer)")
    with tempfile.TemporaryDirectory() as tmp:
        for bundle, printer, filament, print_name in PRESETS[:args.only]:
            for model in args.models:
                try:
                    r = one(Path(tmp), bundle, printer, filament, print_name, model)
                except RuntimeError as exc:
                    print(f"{bundle + ' / ' + printer:58} {model:8} failed: {exc}")
                    continue
                yes = {True: "yes", False: "NO"}
                print(f"{r['preset'][:58]:58} {model:8} {yes[r['start']]:5} {yes[r['end']]:3} "
                      f"{yes[r['temps']]:5} {yes[r['fan']]:3} {yes[r['retract']]:7} "
                      f"{yes[r['inside']]:6} {r['time']:5.3f}  {r['filament']:6.3f}   "
                      f"{r['shortest_layer_s']:8.1f} ({r['slowdown_s']:4.0f})    "
                      f"{yes[r['cooling']]:4}  {r['unmapped']:5}    {r['centre']}")
                if not r["retract"]:
                    print(f"{'':67}retractions (mm): slicerd {r['retract_ours'][:4]}, "
                          f"PrusaSlicer {r['retract_ps'][:4]}")
                if not r["fan"]:
                    print(f"{'':67}fan speeds: slicerd {r['fan_ours']}, PrusaSlicer {r['fan_ps']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``slicerd compare MODEL...``: the paper's section 4.3 comparison, rerunnable.

Per model: DS (as placed, uniform h_min), AAD (as placed, adaptive plan), NSGA
(NSGA-II on the volume error alone, as the paper describes its reference [10]),
GSO (the project's optimizer) and, for honesty, GSO as the paper describes it
(no seeding, no polish, exact objective in the loop). For each: the modelled
volume error (eq. 8), the volume error measured on the sliced layers, the slice
count, Y, the direction and h, evaluations and seconds; for the searches also
the distance to the dense-grid reference optimum of Y.

Writes DIR/table1.csv, DIR/table2.csv, DIR/results.json, DIR/report.md and PNG
plots (convergence, Y over the sphere of directions).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from daemon.cli import config_from_args, load_kernels_telling
from daemon.cli.stages import add_quiet, stage_display
from daemon.config import Config
from gcode.baselines import nsga2, objective_map, plan_volume_error, reference_optimum
from gcode.mesh import load_mesh
from gcode.objective import angles_from_directions, evaluate
from gcode.optimizer import dominant_normals, make_problem, optimize
from gcode.progress import ProgressTracker
from gcode.slicer import (adaptive_plan, measure_volume_error, place_mesh, slice_mesh,
                          solid_for_slicing, uniform_plan)
from gcode.types import Mesh

METHODS = ("DS", "AAD", "NSGA", "GSO", "GSO-paper")
TABLE_METHODS = ("DS", "AAD", "NSGA", "GSO")

# The paper's published Tables 1 and 2 (for the side-by-side in report.md only).
PAPER_TABLE1 = {"Stanford Bunny": (1.05, 0.26, 0.25, 0.21), "Bottle": (14.37, 9.62, 7.86, 5.37),
                "MakeRobot": (23.63, 17.83, 13.91, 11.35)}
PAPER_TABLE2 = {"Stanford Bunny": (825, 65, 583, 473), "Bottle": (517, 105, 342, 326),
                "MakeRobot": (1062, 367, 499, 306)}
PAPER_NAMES = {"bunny": "Stanford Bunny", "bottle": "Bottle", "featuretype": "MakeRobot"}


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "compare", parents=[common],
        help="the paper's DS / AAD / NSGA / GSO comparison (Tables 1-2)",
        description="Run DS, AAD, NSGA-II and GSO on each model and write the paper's Tables "
                    "1 and 2 (volume error, slices), results.json, report.md and plots. "
                    "Default profile: the paper's (config/paper.yaml).")
    p.add_argument("models", nargs="+", metavar="MODEL")
    p.add_argument("--out", default="compare-out", help="output folder (default: compare-out)")
    p.add_argument("--grid", type=int, default=20000,
                   help="directions in the dense reference grid (default 20000)")
    p.add_argument("--samples", type=int, default=None,
                   help="cross-sections per layer for the measured volume error "
                        "(default: slicer.measure_samples)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_quiet(p)
    p.set_defaults(func=run, default_config="paper")


def _unbounded(config: Config):
    """The paper has no build volume: place and slice without one."""
    return dataclasses.replace(config.printer, bed_x_mm=1e6, bed_y_mm=1e6, max_z_mm=1e6)


def _slice_and_measure(mesh: Mesh, direction, plan_fn, config: Config, samples: int):
    printer = _unbounded(config)
    placed = place_mesh(solid_for_slicing(mesh, config.slicer), direction, printer)
    start = time.perf_counter()
    plan = plan_fn(placed)
    sliced = slice_mesh(placed, plan, config.slicer)
    measured = measure_volume_error(placed, sliced, samples, config.slicer)
    return placed, plan, measured, time.perf_counter() - start


# compare_model's stages, for the progress display, weighted alike (the run's ETA is rough)
COMPARE_STAGES = ("loading", "reference", *METHODS)


def compare_tracker(display) -> ProgressTracker:
    return ProgressTracker(display, stages=COMPARE_STAGES,
                           shares=dict.fromkeys(COMPARE_STAGES, 1.0))


def compare_model(path: Path, config: Config, grid: int, samples: int,
                  tracker: ProgressTracker | None = None) -> dict:
    """One model's row of the comparison; ``tracker`` is told each of
    :data:`COMPARE_STAGES` as it starts."""
    stage = (tracker or compare_tracker(None)).stage
    stage("loading")
    mesh = load_mesh(path, config.mesh)
    obj, opt, printer = config.objective, config.optimizer, config.printer
    h_min = printer.min_layer_height_mm
    problem = make_problem(mesh, obj, dataclasses.replace(opt, fit_build_volume=False), printer)

    stage("reference")
    start = time.perf_counter()
    ref_dir, ref_h, ref_y, ref_evals = reference_optimum(problem, mesh, grid=grid)
    _, _, ref_y, _ = evaluate(mesh, ref_dir, ref_h, obj)
    reference = {"direction": [float(v) for v in ref_dir], "layer_height_mm": ref_h,
                 "objective": ref_y, "evaluations": ref_evals,
                 "seconds": time.perf_counter() - start}

    rows: dict[str, dict] = {}
    histories: dict[str, list[float]] = {}
    up = np.array([0.0, 0.0, 1.0])

    def uniform(h):
        # a thinner last layer up to the top, as the pipeline prints: the measured
        # error is then the staircase, not an unprinted band under the top
        return lambda placed: uniform_plan(placed.height_mm, h, h, min_last_layer_mm=h_min,
                                           max_layer_mm=printer.max_layer_height_mm)

    def record(method, direction, h, plan_kind, evaluations, seconds, plan_fn, extra=None):
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        placed, plan, measured, slice_s = _slice_and_measure(mesh, d, plan_fn, config, samples)
        if plan_kind == "uniform":
            dv, t, y, height = evaluate(mesh, d, h, obj)
        else:
            # eq. 8 on the facets as loaded (placed.mesh may carry hole caps)
            raw = place_mesh(mesh, d, _unbounded(config))
            dv = plan_volume_error(raw, plan, obj)
            height = placed.height_mm
            t = float(len(plan))
            y = obj.k1 * dv + obj.k2 * t
        t1, t2 = angles_from_directions(d)
        row = {"method": method, "direction": [float(v) for v in d],
               "theta1_deg": math.degrees(float(t1)), "theta2_deg": math.degrees(float(t2)),
               "layer_height_mm": h if plan_kind == "uniform" else None,
               "plan": plan_kind, "height_mm": height,
               "volume_error_modelled_mm3": dv, "volume_error_measured_mm3": measured,
               "slices": len(plan), "layers_T": t, "objective": y,
               "evaluations": evaluations, "seconds": seconds, "slice_seconds": slice_s}
        if extra:
            row.update(extra)
        rows[method] = row

    stage("DS")
    record("DS", up, h_min, "uniform", 0, 0.0, uniform(h_min))
    stage("AAD")
    first_min = dataclasses.replace(printer, first_layer_height_mm=h_min)
    start = time.perf_counter()
    placed_up = place_mesh(solid_for_slicing(mesh, config.slicer), up, _unbounded(config))
    aad_plan = adaptive_plan(placed_up, first_min, config.slicer)
    aad_s = time.perf_counter() - start
    record("AAD", up, None, "adaptive", 0, aad_s, lambda placed: aad_plan)

    stage("NSGA")
    ns = nsga2(problem, ("volume_error",), opt.population, opt.iterations, opt.seed)
    histories["NSGA"] = list(ns.history_objective)
    record("NSGA", ns.direction, ns.layer_height_mm, "uniform", ns.evaluations, ns.seconds,
           uniform(ns.layer_height_mm))

    stage("GSO")
    unbounded_opt = dataclasses.replace(opt, fit_build_volume=False)
    g = optimize(mesh, obj, unbounded_opt, printer)
    histories["GSO"] = list(g.history)
    record("GSO", g.direction, g.layer_height_mm, "uniform", g.evaluations, g.seconds,
           uniform(g.layer_height_mm))

    pure_opt = dataclasses.replace(unbounded_opt, seed_facet_normals=False, polish=False,
                                   normal_bins=0)
    stage("GSO-paper")
    gp = optimize(mesh, obj, pure_opt, printer)
    histories["GSO-paper"] = list(gp.history)
    record("GSO-paper", gp.direction, gp.layer_height_mm, "uniform", gp.evaluations, gp.seconds,
           uniform(gp.layer_height_mm))

    for method in ("NSGA", "GSO", "GSO-paper"):
        rows[method]["distance_to_reference"] = rows[method]["objective"] / ref_y - 1.0
    flats = dominant_normals(mesh, 20)
    on_flat = bool(len(flats)) and float(np.abs(flats @ np.asarray(g.direction)).max()) > 1 - 1e-9
    return {"model": str(path), "name": path.stem, "facets": mesh.facet_count,
            "gso_on_flat_normal": on_flat,
            "closed": mesh.is_closed, "warnings": list(mesh.warnings),
            "reference": reference, "methods": rows, "histories": histories,
            "_problem": problem}


def _write_tables(out: Path, results: list[dict]) -> None:
    for name, key, fmt in (("table1.csv", "volume_error_modelled_mm3", "{:.3f}"),
                           ("table2.csv", "slices", "{}")):
        with open(out / name, "w", newline="") as fh:
            w = csv.writer(fh)
            header = ["model"] + [f"{m}" for m in TABLE_METHODS]
            if key.startswith("volume"):
                header += [f"{m}_measured" for m in TABLE_METHODS]
            w.writerow(header)
            for r in results:
                row = [r["name"]] + [fmt.format(r["methods"][m][key]) for m in TABLE_METHODS]
                if key.startswith("volume"):
                    row += ["{:.3f}".format(r["methods"][m]["volume_error_measured_mm3"])
                            for m in TABLE_METHODS]
                w.writerow(row)


def _best(r: dict, key: str) -> str:
    return min(TABLE_METHODS, key=lambda m: r["methods"][m][key])


def _report(results: list[dict], config: Config, plots: list[str]) -> str:
    k1, k2 = config.objective.k1, config.objective.k2
    lines = ["# slicerd compare: DS, AAD, NSGA and GSO (the paper's section 4.3)", "",
             f"Profile: {config.source}; Y = {k1:g} dV + {k2:g} T; h in "
             f"[{config.printer.min_layer_height_mm:g}, {config.printer.max_layer_height_mm:g}] mm; "
             f"GSO and NSGA-II: {config.optimizer.iterations} iterations x "
             f"{config.optimizer.population} members, seed {config.optimizer.seed}.", "",
             "dV modelled is eq. 8 (for AAD: each facet steps with the height of the layer holding "
             "its centroid); dV measured is the volume between the stack of sliced layer prisms "
             "and the mesh (symmetric-difference areas of cross-sections integrated over z). "
             "T is eq. 10 (height / h) for uniform plans and the layer count for AAD.", "",
             "## Table 1: volume error (mm^3), modelled / measured", "",
             "| model | " + " | ".join(TABLE_METHODS) + " |",
             "|---|" + "---:|" * len(TABLE_METHODS)]
    for r in results:
        cells = [f"{r['methods'][m]['volume_error_modelled_mm3']:.2f} / "
                 f"{r['methods'][m]['volume_error_measured_mm3']:.2f}" for m in TABLE_METHODS]
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    lines += ["", "## Table 2: number of slices", "",
              "| model | " + " | ".join(TABLE_METHODS) + " |",
              "|---|" + "---:|" * len(TABLE_METHODS)]
    for r in results:
        lines.append(f"| {r['name']} | " + " | ".join(str(r["methods"][m]["slices"])
                                                      for m in TABLE_METHODS) + " |")
    lines += ["", "## Objective Y, choices and cost", "",
              "| model | method | Y | direction (theta1, theta2 deg) | h (mm) | evaluations | "
              "seconds | Y vs reference |", "|---|---|---:|---|---:|---:|---:|---:|"]
    for r in results:
        for m in METHODS:
            row = r["methods"][m]
            h = "adaptive" if row["layer_height_mm"] is None else f"{row['layer_height_mm']:.4f}"
            dist = row.get("distance_to_reference")
            dist = "" if dist is None else f"{dist * 100:+.3f} %"
            lines.append(f"| {r['name']} | {m} | {row['objective']:.2f} | "
                         f"({row['theta1_deg']:.1f}, {row['theta2_deg']:.1f}) | {h} | "
                         f"{row['evaluations']} | {row['seconds']:.3f} | {dist} |")
        ref = r["reference"]
        lines.append(f"| {r['name']} | reference grid | {ref['objective']:.2f} | | "
                     f"{ref['layer_height_mm']:.4f} | {ref['evaluations']} | "
                     f"{ref['seconds']:.2f} | |")
    lines += ["", "## What the measurements say", ""]
    for r in results:
        ms = r["methods"]
        best_dv, best_slices, best_y = (_best(r, "volume_error_modelled_mm3"), _best(r, "slices"),
                                        _best(r, "objective"))
        lines.append(f"**{r['name']}** ({r['facets']} facets"
                     f"{'' if r['closed'] else ', open mesh'}): lowest modelled dV: {best_dv}; "
                     f"fewest slices: {best_slices}; lowest Y: {best_y}. "
                     f"GSO is {ms['GSO']['distance_to_reference'] * 100:+.3f} % from the reference "
                     f"optimum of Y; the paper-only GSO "
                     f"{ms['GSO-paper']['distance_to_reference'] * 100:+.3f} %.")
        notes = []
        if best_dv != "GSO":
            notes.append(f"{best_dv} beats GSO on volume error: "
                         + ("NSGA minimises dV alone, so it takes h_min and the direction of least "
                            "stepped area, and has the lowest dV by construction; GSO trades dV "
                            "for fewer layers through k2 T" if best_dv == "NSGA" else
                            f"{best_dv} slices at h_min, and GSO trades dV for fewer layers "
                            "through k2 T"))
            ties = [m for m in TABLE_METHODS if m != best_dv and math.isclose(
                ms[m]["volume_error_modelled_mm3"], ms[best_dv]["volume_error_modelled_mm3"],
                rel_tol=1e-6)]
            if ties:
                notes.append(f"{' and '.join(ties)} ties with {best_dv} on volume error (the same "
                             "direction at h_min)")
        if best_slices != "GSO":
            notes.append(f"{best_slices} has fewer slices than GSO: "
                         + ("AAD takes thick layers wherever the section barely changes (up to "
                            f"h_max = {config.printer.max_layer_height_mm:g} mm), which the uniform "
                            "plan of the paper's method cannot" if best_slices == "AAD" else
                            "it chose a thicker uniform h"))
        if best_y != "GSO":
            notes.append(f"{best_y} has a lower Y than GSO (within {ms['GSO']['objective'] / ms[best_y]['objective'] * 100 - 100:.2f} %)"
                         + (": AAD's adaptive plan is not in GSO's search space (one uniform h)"
                            if best_y == "AAD" else ""))
        pure = ms["GSO-paper"]["distance_to_reference"]
        if pure > 1e-3:
            why = (" the optimum lies exactly on a flat face's normal, where eq. 9 drops that face's "
                   "whole step: a set of measure zero that a random search does not hit, and that "
                   "the seeding with facet normals finds" if r["gso_on_flat_normal"] else
                   " it stopped in another basin")
            notes.append(f"GSO as the paper describes it (random start, no polish) ends "
                         f"{pure * 100:.2f} % above the reference:{why}")
        if ms["NSGA"]["evaluations"]:
            notes.append(f"NSGA-II used {ms['NSGA']['evaluations']} evaluations in "
                         f"{ms['NSGA']['seconds']:.3f} s, GSO {ms['GSO']['evaluations']} in "
                         f"{ms['GSO']['seconds']:.3f} s")
        lines += [f"- {n}." for n in notes] + [""]
    ratios = [r["methods"][m]["volume_error_measured_mm3"] / r["methods"][m]["volume_error_modelled_mm3"]
              for r in results for m in ("DS", "GSO")
              if r["methods"][m]["volume_error_modelled_mm3"] > 0]
    if ratios:
        lines += ["## Modelled against measured volume error", "",
                  f"Measured / modelled dV for DS and GSO: {min(ratios):.2f} .. {max(ratios):.2f}. "
                  "Eq. 3 counts, per layer and facet, the whole triangle between the stair and the "
                  "slope (h^2 cos / (2 sin)); a slicer that cuts each layer at its mid-height leaves "
                  "half of it outside and half inside, two triangles of a quarter each, so for sloped "
                  "faces the measured symmetric difference is about half of eq. 8. Faces the model "
                  "counts as 0 (flat, eq. 9; vertical) still cost a little measured volume where a "
                  "layer boundary does not meet them exactly.", ""]
    lines += ["## Against the paper's published numbers", "",
              "The paper's Tables 1 and 2 (below) put GSO first on both volume error and slices "
              "for all three models. Its volume errors (0.21 mm^3 for the bunny) cannot follow from "
              "its own eq. 8 at the printed scale: with h >= 0.07 mm, dV = h/2 * sum c_j A_j is of the "
              "order of h times half the surface area (hundreds of mm^3 for a 90 mm bunny). Our "
              "numbers come from the formulas as printed, on models of the stated sizes, so only "
              "orderings are comparable; where our ordering differs, the sections above say which "
              "method wins and why.", "",
              "| paper model | DS | AAD | NSGA | GSO | slices DS | AAD | NSGA | GSO |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, t1 in PAPER_TABLE1.items():
        t2 = PAPER_TABLE2[name]
        lines.append(f"| {name} | " + " | ".join(f"{v:g}" for v in t1) + " | "
                     + " | ".join(str(v) for v in t2) + " |")
    ours = {PAPER_NAMES.get(r["name"]): r for r in results if r["name"] in PAPER_NAMES}
    if ours:
        lines += ["", "Orderings (best first), ours against the paper's:", ""]
        for name, r in ours.items():
            paper_dv = [m for _, m in sorted(zip(PAPER_TABLE1[name], TABLE_METHODS))]
            paper_sl = [m for _, m in sorted(zip(PAPER_TABLE2[name], TABLE_METHODS))]
            our_dv = sorted(TABLE_METHODS, key=lambda m: r["methods"][m]["volume_error_modelled_mm3"])
            our_sl = sorted(TABLE_METHODS, key=lambda m: r["methods"][m]["slices"])
            lines.append(f"- {name} ({r['name']}): dV ours {' < '.join(our_dv)}, paper "
                         f"{' < '.join(paper_dv)}; slices ours {' < '.join(our_sl)}, paper "
                         f"{' < '.join(paper_sl)}.")
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(lines) + "\n"


def _plots(out: Path, result: dict) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = result["name"]
    files = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for method, hist in result["histories"].items():
        if hist:
            ax.plot(np.arange(1, len(hist) + 1), hist, label=method)
    ax.axhline(result["reference"]["objective"], color="k", ls="--", lw=0.8, label="reference")
    ax.set_xlabel("iteration / generation")
    ax.set_ylabel("best-so-far Y (search-loop objective)")
    ax.set_yscale("log")
    ax.set_title(f"{name}: convergence")
    ax.legend()
    fig.tight_layout()
    files.append(f"{name}-convergence.png")
    fig.savefig(out / files[-1], dpi=110)
    plt.close(fig)

    theta1 = np.linspace(0, math.pi, 91)
    theta2 = np.linspace(0, 2 * math.pi, 181)
    y = objective_map(result["_problem"], theta1, theta2)
    fig, ax = plt.subplots(figsize=(8, 4.2))
    mesh = ax.pcolormesh(np.degrees(theta2), np.degrees(theta1), y, shading="auto",
                         cmap="viridis", norm=matplotlib.colors.LogNorm())
    fig.colorbar(mesh, ax=ax, label="Y at h*(P)")
    markers = {"GSO": "*", "NSGA": "^", "DS": "s", "GSO-paper": "x"}
    for method, marker in markers.items():
        d = np.array(result["methods"][method]["direction"])
        for sign in (1, -1):         # P and -P are one choice for the objective
            t1, t2 = angles_from_directions(sign * d)
            ax.plot(math.degrees(float(t2)), math.degrees(float(t1)), marker, color="w",
                    mec="k", ms=10, label=method if sign == 1 else None)
    ax.set_xlabel("theta2 (deg)")
    ax.set_ylabel("theta1 (deg)")
    ax.set_title(f"{name}: Y over the sphere of directions")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    files.append(f"{name}-objective-map.png")
    fig.savefig(out / files[-1], dpi=110)
    plt.close(fig)
    return files


def run(args) -> int:
    config = config_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    samples = args.samples or config.slicer.measure_samples
    load_kernels_telling()          # so that the first model's timings are the optimizers' own
    results, plots = [], []
    for model in args.models:
        path = Path(model)
        print(f"slicerd compare: {path.name} ...", file=sys.stderr, flush=True)
        display = stage_display(args, prefix=f"{path.name}: ")
        try:
            r = compare_model(path, config, args.grid, samples, compare_tracker(display))
        finally:
            if display is not None:
                display.close()
        if not args.no_plots:
            plots += _plots(out, r)
        results.append(r)
    _write_tables(out, results)
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    (out / "results.json").write_text(json.dumps({"profile": config.source, "results": clean},
                                                 indent=2))
    (out / "report.md").write_text(_report(results, config, plots))
    for r in results:
        ms = r["methods"]
        print(f"{r['name']:14s} " + "  ".join(
            f"{m} dV {ms[m]['volume_error_modelled_mm3']:.1f}/{ms[m]['volume_error_measured_mm3']:.1f} "
            f"n {ms[m]['slices']}" for m in TABLE_METHODS))
    print(f"wrote {out}/table1.csv, table2.csv, results.json, report.md"
          + (f" and {len(plots)} plots" if plots else ""))
    return 0

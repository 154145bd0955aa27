"""GSO (paper section 3) and the optimize command, checked against a slow reference."""

import math

import numpy as np
import pytest
import trimesh
from scipy.optimize import minimize

from conftest import REPO, model_path
from daemon.config import load_config
from gcode.errors import InputError
from gcode.mesh import load_mesh, mesh_from_trimesh
from gcode.objective import evaluate
from gcode.optimizer import (fibonacci_directions, head_direction, keep_inside, make_problem,
                             optimize, polish)

PAPER = load_config(REPO / "config" / "paper.yaml")
DEFAULT = load_config(None)
MODELS = ["bunny.stl", "bottle.stl", "featuretype.stl", "fandisk.stl", "rocker-arm.stl",
          "teapot.stl", "xyz-cube.stl", "tray-oversize.stl", "utah-teapot.stl"]


def reference_optimum(mesh, config, grid=8000):
    """Dense direction grid with the analytic h*, then Nelder-Mead from the best
    grid points: independent of the optimizer's own code."""
    k1, k2 = config.objective.k1, config.objective.k2
    lo, hi = config.printer.min_layer_height_mm, config.printer.max_layer_height_mm
    flat_cos = math.cos(math.radians(config.objective.flat_tolerance_deg))
    normals, areas, verts = mesh.face_normals, mesh.face_areas, mesh.vertices

    def y_of(d):
        c = np.abs(d @ normals.T)
        c[c > flat_cos] = 0.0
        s = c @ areas
        proj = d @ verts.T
        height = proj.max(axis=1) - proj.min(axis=1)
        with np.errstate(divide="ignore"):           # s = 0: no step at all, h = h_max
            h = np.clip(np.sqrt(2 * k2 * height / (k1 * s)), lo, hi)
        return k1 * s * h / 2 + k2 * height / h

    # the grid, the axes and the normals of flat faces (eq. 9 makes Y drop exactly
    # on a flat face's normal, which no grid samples); faces grouped by normal here
    # independently of the optimizer's own seeding
    key = np.round(normals, 6)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    area = np.bincount(inv.ravel(), weights=areas)
    flats = uniq[np.argsort(area)[::-1][:20]]
    flats = flats / np.linalg.norm(flats, axis=1, keepdims=True)
    dirs = np.vstack([fibonacci_directions(grid), np.eye(3), flats])
    ys = np.concatenate([y_of(dirs[i:i + 400]) for i in range(0, len(dirs), 400)])
    best = float(ys.min())
    for i in np.argsort(ys)[:6]:
        t1, t2 = math.acos(dirs[i, 2]), math.atan2(dirs[i, 1], dirs[i, 0])
        f = lambda a: float(y_of(np.array([[math.sin(a[0]) * math.cos(a[1]),
                                            math.sin(a[0]) * math.sin(a[1]), math.cos(a[0])]]))[0])
        res = minimize(f, [t1, t2], method="Nelder-Mead",
                       options={"xatol": 1e-6, "fatol": 1e-9, "initial_simplex":
                                [[t1, t2], [t1 + 0.02, t2], [t1, t2 + 0.02]]})
        best = min(best, float(res.fun))
    return best


@pytest.mark.parametrize("name", MODELS)
def test_gso_reaches_the_reference_optimum_with_the_paper_profile(name):
    mesh = load_mesh(model_path(name))
    result = optimize(mesh, PAPER.objective, PAPER.optimizer, PAPER.printer)
    reference = reference_optimum(mesh, PAPER)
    assert result.objective <= reference * 1.001, (result.objective, reference)
    # (GSO may sit a hair lower: just inside the flat tolerance of a large face, eq. 9)
    assert result.objective >= reference * (1 - 1e-3), "the reference missed the optimum"
    # the reported Y is the formula at the reported point
    dv, t, y, _ = evaluate(mesh, result.direction, result.layer_height_mm, PAPER.objective)
    assert result.objective == pytest.approx(y, rel=1e-12)
    assert result.volume_error_mm3 == pytest.approx(dv, rel=1e-12)
    assert result.layers == pytest.approx(t, rel=1e-12)
    assert 0.07 <= result.layer_height_mm <= 1.9
    assert result.objective <= result.objective_as_placed * (1 + 1e-12)


def test_deterministic_for_a_seed_and_history_is_best_so_far():
    mesh = load_mesh(model_path("teapot.stl"))
    a = optimize(mesh, PAPER.objective, PAPER.optimizer, PAPER.printer)
    b = optimize(mesh, PAPER.objective, PAPER.optimizer, PAPER.printer)
    assert a.direction == b.direction and a.layer_height_mm == b.layer_height_mm
    assert a.history == b.history
    assert len(a.history) == PAPER.optimizer.iterations
    assert all(x >= y for x, y in zip(a.history, a.history[1:]))
    assert a.evaluations >= PAPER.optimizer.population * (PAPER.optimizer.iterations + 1)


def test_pure_gso_without_the_extras_is_a_real_search():
    mesh = load_mesh(model_path("teapot.stl"))
    cfg = load_config(REPO / "config" / "paper.yaml",
                      ["optimizer.seed_facet_normals=false", "optimizer.polish=false",
                       "optimizer.normal_bins=0"])
    result = optimize(mesh, cfg.objective, cfg.optimizer, cfg.printer)
    # a real search: it improves on its first iteration, and what it reports is
    # its own best point (no polish moved it)
    assert result.history[-1] < result.history[0]
    assert result.objective == pytest.approx(result.history[-1], rel=1e-9)


def test_tilted_cube_lands_on_a_face():
    tm = trimesh.creation.box(extents=(20, 20, 20))
    tm.apply_transform(trimesh.transformations.rotation_matrix(0.44, [1, 0, 0]))
    tm.apply_transform(trimesh.transformations.rotation_matrix(0.17, [0, 1, 0]))
    mesh = mesh_from_trimesh("tilted.stl", tm)
    result = optimize(mesh, DEFAULT.objective, DEFAULT.optimizer, DEFAULT.printer)
    # a face normal: no staircase at all, and the least possible height
    assert result.volume_error_mm3 == pytest.approx(0.0, abs=1e-9)
    assert result.height_mm == pytest.approx(20.0, rel=1e-9)
    assert np.abs(mesh.face_normals @ np.array(result.direction)).max() == pytest.approx(1, abs=1e-9)
    # the side put on the bed is a face whose normal points down
    assert (mesh.face_normals @ np.array(result.direction)).min() == pytest.approx(-1, abs=1e-9)


def test_default_profile_snaps_the_layer_height_and_fits_the_bed():
    mesh = load_mesh(model_path("bottle.stl"))
    result = optimize(mesh, DEFAULT.objective, DEFAULT.optimizer, DEFAULT.printer)
    step = DEFAULT.printer.z_step_mm
    assert abs(result.layer_height_mm / step - round(result.layer_height_mm / step)) < 1e-9
    assert DEFAULT.printer.min_layer_height_mm <= result.layer_height_mm <= 0.32
    assert result.height_mm <= DEFAULT.printer.max_z_mm


def test_a_model_that_fits_in_no_direction_is_refused():
    mesh = load_mesh(model_path("tray-oversize.stl"))
    with pytest.raises(InputError) as err:
        optimize(mesh, DEFAULT.objective, DEFAULT.optimizer, DEFAULT.printer)
    msg = str(err.value)
    assert "tray-oversize.stl" in msg and "355.6 x 3.2 x 355.6 mm" in msg
    assert "220 x 220 x 250 mm" in msg and "\n" not in msg


def test_fit_constraint_picks_a_direction_that_fits():
    # a 300 mm rod: only an upright-ish placement (height <= 250 after tilting is
    # impossible), so it must lie diagonally on a bed big enough for it
    tm = trimesh.creation.box(extents=(290, 8, 8))
    mesh = mesh_from_trimesh("rod.stl", tm)
    cfg = load_config(None, ["printer.bed_x_mm=220", "printer.bed_y_mm=220"])
    result = optimize(mesh, cfg.objective, cfg.optimizer, cfg.printer)
    problem = make_problem(mesh, cfg.objective, cfg.optimizer, cfg.printer)
    d = np.array([result.direction])
    assert problem.fit.feasible(d, problem.model.height(d))[0]
    assert result.height_mm <= cfg.printer.max_z_mm


@pytest.mark.parametrize("name", ["bunny.stl", "xyz-cube.stl", "featuretype.stl"])
def test_polish_reports_the_exact_objective_where_it_stops(name):
    # the polish sums the facets far from P's equator as one vector (their sign
    # is fixed near its centre): what it reports must be the slow path's Y there
    mesh = load_mesh(model_path(name))
    problem = make_problem(mesh, PAPER.objective, PAPER.optimizer, PAPER.printer)
    rng = np.random.default_rng(2)
    starts = np.vstack([rng.normal(size=(3, 3)), np.eye(3) + rng.normal(scale=0.01, size=(3, 3))])
    for start in starts:
        d, y, h, count = polish(problem, start / np.linalg.norm(start), end_step_rad=1e-4)
        assert count > 8
        _, _, slow, _ = evaluate(mesh, d, h, PAPER.objective)
        assert y == pytest.approx(slow, rel=1e-9)
        # and no worse than where it started
        _, start_h = problem.at_best_h(start[None, :] / np.linalg.norm(start),
                                       *problem.model.exact_few(start / np.linalg.norm(start)))
        assert y <= evaluate(mesh, start, float(start_h[0]), PAPER.objective)[2] * (1 + 1e-12)


def test_head_direction_is_eq_11():
    phi = np.array([[0.3, -0.7], [math.pi / 4, math.pi / 4]])
    d = head_direction(phi)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    np.testing.assert_allclose(d[0], [math.cos(0.3) * math.cos(-0.7), math.sin(0.3) * math.cos(-0.7),
                                      math.sin(-0.7)])


def test_keep_inside_keeps_the_direction():
    mesh = load_mesh(model_path("xyz-cube.stl"))
    problem = make_problem(mesh, PAPER.objective, PAPER.optimizer, PAPER.printer)
    x = np.random.default_rng(0).normal(scale=8, size=(500, 3))
    y = keep_inside(x, problem)
    assert np.all((y[:, 0] >= 0) & (y[:, 0] <= math.pi))
    assert np.all((y[:, 1] >= 0) & (y[:, 1] < 2 * math.pi))
    assert np.all((y[:, 2] >= 0.07) & (y[:, 2] <= 1.9))
    def p(a):
        return np.stack([np.sin(a[:, 0]) * np.cos(a[:, 1]), np.sin(a[:, 0]) * np.sin(a[:, 1]),
                         np.cos(a[:, 0])], axis=1)
    np.testing.assert_allclose(p(y), p(x), atol=1e-9)


@pytest.mark.parametrize("name, profile, axis", [
    ("fandisk.stl", "paper", 2), ("fandisk.stl", "default", 2)])
def test_a_flat_face_lands_exactly_on_the_bed(name, profile, axis):
    # issue 12: the search stopped 0.5 degree off the face (the edge of eq. 9's
    # flat tolerance), so the face touched the bed on a sliver
    from gcode.objective import BED_CONTACT_MM, bed_contact_mm2

    config = DEFAULT if profile == "default" else PAPER
    mesh = load_mesh(model_path(name))
    result = optimize(mesh, config.objective, config.optimizer, config.printer)
    d = np.array(result.direction)
    assert sorted(np.abs(d).tolist()) == [0.0, 0.0, 1.0]
    if axis is not None:
        assert abs(d[axis]) == 1.0
    assert result.bed_contact_mm2 == pytest.approx(
        bed_contact_mm2(mesh, d, config.objective.flat_tolerance_deg), rel=1e-12)
    # the face on the bed: all of its facets, against a fresh sum over the facets
    # facing straight down at the extreme
    down = np.flatnonzero(mesh.face_normals @ d == -1.0)
    low = (mesh.vertices[mesh.faces[down]].mean(axis=1) @ d
           <= (mesh.vertices @ d).min() + BED_CONTACT_MM)
    face_mm2 = float(mesh.face_areas[down[low]].sum())
    assert result.bed_contact_mm2 >= face_mm2 > 0
    if name == "fandisk.stl":
        assert face_mm2 == pytest.approx(4366, rel=0.01)


def test_a_bottom_faceted_as_a_shallow_cone_lands_on_its_axis():
    # issue 27: the open Utah teapot's 114 mm^2 bottom is a fan of 40 facets, each 0.32
    # degree off -Z (a cone 0.034 mm deep); each facet touches the bed, and the snap took
    # the largest one: Y 406.78, 0.34 % above the optimum. The face is all 40, on its axis
    from gcode.optimizer import snap_to_bed_face

    mesh = load_mesh(model_path("utah-teapot.stl"))
    problem = make_problem(mesh, PAPER.objective, PAPER.optimizer, PAPER.printer)
    cone = np.flatnonzero(mesh.face_normals[:, 2] < -math.cos(math.radians(0.5)))
    assert len(cone) == 40
    tilt = np.degrees(np.arccos(-mesh.face_normals[cone, 2]))
    assert np.all((tilt > 0.3) & (tilt < 0.35))
    for facet in cone[:: 7]:
        d = -mesh.face_normals[facet]               # where the search stopped: one facet
        snapped = snap_to_bed_face(mesh, d, PAPER.objective.flat_tolerance_deg,
                                   problem.model.hull, bed_only=True)
        assert snapped.tolist() == [0.0, 0.0, 1.0]
    # a CAD face keeps its own normal: fandisk's base, not its near-flat neighbours
    fandisk = load_mesh(model_path("fandisk.stl"))
    hull = make_problem(fandisk, PAPER.objective, PAPER.optimizer, PAPER.printer).model.hull
    tilted = np.array([0.004, -0.003, -1.0])
    assert snap_to_bed_face(fandisk, tilted / np.linalg.norm(tilted), 0.5, hull,
                            bed_only=True).tolist() == [0.0, 0.0, -1.0]


LAYER_MODELS = ["bunny.stl", "bottle.stl", "featuretype.stl", "fandisk.stl", "rocker-arm.stl",
                "teapot.stl", "xyz-cube.stl"]


@pytest.mark.parametrize("name", LAYER_MODELS)
def test_default_layer_height_is_a_real_choice_and_fine_is_thinner(name):
    # issue 12: the paper's weights put h on the printer's minimum; the printable form
    # weighs surface error against time
    mesh = load_mesh(model_path(name))
    result = optimize(mesh, DEFAULT.objective, DEFAULT.optimizer, DEFAULT.printer)
    assert 0.12 <= result.layer_height_mm <= 0.28
    assert result.objective_form == "printable" and result.time_s > 0
    fine = load_config("fine")
    thin = optimize(mesh, fine.objective, fine.optimizer, fine.printer)
    assert thin.layer_height_mm < result.layer_height_mm
    # the reported Y is the slow path's sum of the terms at the reported point
    from gcode.objective import evaluate_terms
    t = evaluate_terms(mesh, result.direction, result.layer_height_mm, DEFAULT.objective)
    assert result.objective == pytest.approx(t.objective, rel=1e-12)
    assert result.support_mm3 == pytest.approx(t.support_mm3, rel=1e-12)


def test_paper_profile_keeps_eq_1():
    assert PAPER.objective.form == "paper"
    mesh = load_mesh(model_path("bottle.stl"))
    result = optimize(mesh, PAPER.objective, PAPER.optimizer, PAPER.printer)
    _, _, y, _ = evaluate(mesh, result.direction, result.layer_height_mm, PAPER.objective)
    assert result.objective == y and result.time_s == 0.0 and result.ridge_error_mm3 == 0.0


@pytest.mark.parametrize("name", ["bunny.stl", "fandisk.stl", "rocker-arm.stl"])
def test_printable_polish_reports_the_slow_paths_y(name):
    # the polish's local split also sums the support of the facets far from the
    # overhang angle as one matrix, and keeps the cap's centroids for the contact
    from gcode.objective import evaluate_terms

    mesh = load_mesh(model_path(name))
    problem = make_problem(mesh, DEFAULT.objective, DEFAULT.optimizer, DEFAULT.printer)
    rng = np.random.default_rng(5)
    starts = np.vstack([rng.normal(size=(4, 3)), -np.eye(3) + rng.normal(scale=0.003, size=(3, 3))])
    for start in starts:
        d, y, h, count = polish(problem, start / np.linalg.norm(start), end_step_rad=1e-4)
        assert count > 8
        if math.isfinite(y):
            t = evaluate_terms(mesh, d, h, DEFAULT.objective)
            assert y == pytest.approx(t.objective, rel=1e-9)


def test_a_tie_keeps_the_model_as_given():
    # issue 27: the XYZ cube's two faces tie within objective.keep_as_given_s (its
    # engraved letters' support estimate differs by ~7.5 s): it prints as drawn, Z up, not
    # upside down with the engraved Z on the bed; with the rule off the optimum is -Z
    import dataclasses

    mesh = load_mesh(model_path("xyz-cube.stl"))
    kept = optimize(mesh, DEFAULT.objective, DEFAULT.optimizer, DEFAULT.printer)
    assert kept.direction == (0.0, 0.0, 1.0)
    assert kept.objective == pytest.approx(kept.objective_as_placed, rel=1e-9)
    off = dataclasses.replace(DEFAULT.objective, keep_as_given_s=0.0)
    best = optimize(mesh, off, DEFAULT.optimizer, DEFAULT.printer)
    assert best.direction == (0.0, 0.0, -1.0)
    assert best.objective < kept.objective <= best.objective + DEFAULT.objective.keep_as_given_s

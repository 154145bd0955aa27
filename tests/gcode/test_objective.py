"""The objective (paper section 2) against closed forms and the slow obvious path."""

import math

import numpy as np
import pytest
import trimesh

from gcode.mesh import mesh_from_trimesh
from gcode.objective import (angles_from_directions, best_layer_height, build_model,
                             directions_from_angles, evaluate)
from gcode.settings import ObjectiveSettings

SETTINGS = ObjectiveSettings()


def box(x=20.0, y=10.0, z=5.0):
    return mesh_from_trimesh("box.stl", trimesh.creation.box(extents=(x, y, z)))


def random_directions(count, seed=0):
    d = np.random.default_rng(seed).normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_angles_round_trip():
    d = random_directions(200)
    t1, t2 = angles_from_directions(d)
    assert np.all((t1 >= 0) & (t1 <= math.pi)) and np.all((t2 >= 0) & (t2 < 2 * math.pi))
    np.testing.assert_allclose(directions_from_angles(t1, t2), d, atol=1e-12)


def test_box_along_an_axis_has_no_step():
    # vertical faces: c = |P.N| = 0; horizontal faces lie in layer planes: c = 0 (eq. 9)
    dv, t, y, height = evaluate(box(), (0, 0, 1), 0.2, SETTINGS)
    assert dv == 0.0
    assert height == pytest.approx(5.0)
    assert t == pytest.approx(25.0)
    assert y == pytest.approx(SETTINGS.k2 * 25.0)


def test_box_tilted_matches_hand_sum():
    # P in the x-z plane at 30 degrees from z: faces +-x (area 50 each) have c = sin 30,
    # faces +-z (area 200 each) have c = cos 30, faces +-y are vertical
    p = (math.sin(math.radians(30)), 0.0, math.cos(math.radians(30)))
    h = 0.25
    dv, t, _, height = evaluate(box(), p, h, SETTINGS)
    expected = h / 2 * (2 * 10 * 5 * 0.5 + 2 * 20 * 10 * math.cos(math.radians(30)))
    assert dv == pytest.approx(expected, rel=1e-12)
    assert height == pytest.approx(20 * 0.5 + 5 * math.cos(math.radians(30)), rel=1e-12)
    assert t == pytest.approx(height / h)


def test_flat_tolerance_switches_a_face_off():
    mesh = box()
    tilt = math.radians(0.4)   # inside the 0.5 degree tolerance: top and bottom count 0
    inside = evaluate(mesh, (math.sin(tilt), 0, math.cos(tilt)), 0.2, SETTINGS)[0]
    tilt = math.radians(0.6)   # outside: they count with c = cos(0.6 deg)
    outside = evaluate(mesh, (math.sin(tilt), 0, math.cos(tilt)), 0.2, SETTINGS)[0]
    assert inside == pytest.approx(0.1 * 2 * 50 * math.sin(math.radians(0.4)))
    assert outside > 0.1 * 2 * 200 * 0.99


def test_sphere_stepped_area_is_half_the_surface_in_every_direction():
    # for a sphere, sum A |N.P| -> integral of |cos| over the sphere = 2 pi r^2
    r = 10.0
    mesh = mesh_from_trimesh("sphere.stl", trimesh.creation.icosphere(subdivisions=5, radius=r))
    for p in random_directions(5):
        dv = evaluate(mesh, p, 2.0, SETTINGS)[0]          # h = 2: dV = S
        assert dv == pytest.approx(mesh.area_mm2 / 2, rel=5e-3)
        assert dv == pytest.approx(2 * math.pi * r * r, rel=1e-2)


@pytest.mark.parametrize("name", ["sphere", "torus", "box"])
def test_fast_paths_agree_with_the_slow_one(name):
    tm = {"sphere": trimesh.creation.icosphere(subdivisions=4, radius=12),
          "torus": trimesh.creation.torus(major_radius=20, minor_radius=6),
          "box": trimesh.creation.box(extents=(30, 20, 10))}[name]
    mesh = mesh_from_trimesh(f"{name}.stl", tm)
    model = build_model(mesh, SETTINGS, normal_bins=12)
    d = np.vstack([random_directions(300), np.eye(3), -np.eye(3)])
    slow = np.array([evaluate(mesh, p, 2.0, SETTINGS)[0] for p in d])
    heights = np.array([evaluate(mesh, p, 1.0, SETTINGS)[3] for p in d])
    np.testing.assert_allclose(model.stepped_exact(d), slow, rtol=1e-9)
    np.testing.assert_allclose(model.stepped_exact32(d), slow, rtol=1e-5)
    np.testing.assert_allclose(model.height(d), heights, rtol=1e-12)
    # the compiled paths: exact S, and the height by climbing the hull's edges
    exact_s, climbed = model.exact_few(d)
    np.testing.assert_allclose(exact_s, slow, rtol=1e-9)
    np.testing.assert_allclose(climbed, heights, rtol=1e-12)
    np.testing.assert_allclose(model.height_fast(d), heights, rtol=1e-12)
    # the binned search-loop path: never above the exact value, and close to it
    fast = model.stepped_fast(d)
    assert np.all(fast <= slow * (1 + 1e-5) + 1e-9)
    np.testing.assert_allclose(fast, slow, rtol=2e-2)


@pytest.mark.parametrize("name", ["bunny.stl", "rocker-arm.stl", "xyz-cube.stl"])
def test_climbing_the_hull_gives_the_height_on_real_models(name):
    from conftest import model_path
    from gcode.mesh import load_mesh

    mesh = load_mesh(model_path(name))
    model = build_model(mesh, SETTINGS, normal_bins=12)
    d = np.vstack([random_directions(2000, seed=5), np.eye(3), -np.eye(3)])
    proj = d @ mesh.vertices.T                          # every vertex: the obvious way
    np.testing.assert_allclose(model.height_fast(d), proj.max(axis=1) - proj.min(axis=1),
                               rtol=1e-12)


def test_flat_cut_equals_brute_force_near_flat_faces():
    mesh = box()
    model = build_model(mesh, SETTINGS, normal_bins=12)
    # directions just inside and outside the tolerance of each face, and near cube-map
    # edges (45 degrees), where the normal hash must look on both faces
    rng = np.random.default_rng(3)
    base = np.vstack([np.eye(3), -np.eye(3), np.array([[1, 1, 0], [1, 0, -1], [1, 1, 1]])])
    base = base / np.linalg.norm(base, axis=1, keepdims=True)
    d = base[rng.integers(0, len(base), 400)] + rng.normal(scale=0.012, size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.abs(d @ model.normals.T)
    brute = np.where(c > model.flat_cos, c, 0.0) @ model.areas
    np.testing.assert_allclose(model.flat_cut(d), brute, rtol=1e-12, atol=1e-12)


def test_best_layer_height_is_the_minimum():
    k1, k2 = 0.6, 0.4
    s, height = np.array([900.0, 50.0, 1e6]), np.array([40.0, 40.0, 40.0])
    h = best_layer_height(s, height, k1, k2, 0.07, 1.9)
    grid = np.linspace(0.07, 1.9, 200001)
    for i in range(3):
        y = k1 * s[i] * grid / 2 + k2 * height[i] / grid
        assert h[i] == pytest.approx(grid[np.argmin(y)], abs=2e-5)
    assert h[2] == 0.07      # clipped at the lower bound
    # snapped: a multiple of the step, and no worse than any other multiple
    hs = best_layer_height(s, height, k1, k2, 0.08, 0.32, z_step=0.04)
    mult = np.arange(2, 9) * 0.04
    for i in range(3):
        assert round(hs[i] / 0.04, 9) == round(hs[i] / 0.04)
        y = k1 * s[i] * mult / 2 + k2 * height[i] / mult
        assert k1 * s[i] * hs[i] / 2 + k2 * height[i] / hs[i] == pytest.approx(y.min())


# --- the printable form (issue 12): support estimate, bed contact, kernels vs slow path

from gcode.objective import (RIDGE, bed_contact_mm2, coefficients, evaluate_terms,  # noqa: E402
                             support_estimate_mm3)

PRINTABLE = ObjectiveSettings(form="printable")


def table(top=40.0, leg=10.0, height=30.0, slab=5.0):
    """A T / table: a top slab top x top x slab on a square leg leg x leg x
    (height - slab), standing on the leg's foot at z = 0."""
    top_box = trimesh.creation.box(extents=(top, top, slab))
    top_box.apply_translation((0, 0, height - slab / 2))
    leg_box = trimesh.creation.box(extents=(leg, leg, height - slab))
    leg_box.apply_translation((0, 0, (height - slab) / 2))
    return mesh_from_trimesh("table.stl", trimesh.util.concatenate([top_box, leg_box]))


def test_cube_bed_contact_is_the_face_area():
    mesh = box(20, 20, 20)
    for d in ([0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0]):
        assert bed_contact_mm2(mesh, d, 0.5) == pytest.approx(400.0, rel=1e-12)
    # tilted beyond the flat tolerance: an edge on the bed, no face
    tilt = [math.sin(math.radians(1.0)), 0, math.cos(math.radians(1.0))]
    assert bed_contact_mm2(mesh, tilt, 0.5) == 0.0
    # and a cube has nothing to support on any axis
    assert support_estimate_mm3(mesh, [0, 0, 1], 50.0) == pytest.approx(0.0, abs=1e-9)


def test_table_support_is_the_hand_computed_volume():
    # upright: the top's underside outside the leg (40^2 - 10^2 mm^2) hangs 25 mm above
    # the bed; the leg's foot is on the bed (0 mm): 1500 * 25 mm^3. The two boxes are
    # separate shells, so the leg's top face under the slab counts too (100 mm^2 facing
    # up: not down, 0) and the slab's underside over the leg (100 mm^2 at 25 mm) counts:
    # the estimate is every downward face times its height.
    mesh = table()
    assert support_estimate_mm3(mesh, [0, 0, 1], 50.0) == pytest.approx(1600 * 25, rel=1e-12)
    # upside down (on the top's face) only the leg's top face, inside the slab, faces
    # down above the bed (100 mm^2 at 5 mm); the leg's foot now faces up
    assert support_estimate_mm3(mesh, [0, 0, -1], 50.0) == pytest.approx(100 * 5, rel=1e-12)
    assert bed_contact_mm2(mesh, [0, 0, -1], 0.5) == pytest.approx(1600, rel=1e-12)
    assert bed_contact_mm2(mesh, [0, 0, 1], 0.5) == pytest.approx(100, rel=1e-12)
    # a facet 45 degrees from vertical needs no support at 50 degrees, and does at 40
    wedge = [math.sin(math.radians(45)), 0, math.cos(math.radians(45))]
    assert support_estimate_mm3(box(), wedge, 50.0) == 0.0
    assert support_estimate_mm3(box(), wedge, 40.0) > 0.0


def slow_terms(mesh, d, settings):
    """(S, H, support, contact): the obvious numpy sums, facet by facet."""
    d = np.asarray(d, dtype=np.float64) / np.linalg.norm(d)
    c = mesh.face_normals @ d
    flat = math.cos(math.radians(settings.flat_tolerance_deg))
    s = float(np.sum(np.where(np.abs(c) > flat, 0.0, np.abs(c)) * mesh.face_areas))
    proj = mesh.vertices @ d
    centre = mesh.vertices[mesh.faces].mean(axis=1) @ d - proj.min()
    down = c < -math.sin(math.radians(settings.overhang_angle_deg))
    support = float(np.sum((mesh.face_areas * -c * centre)[down]))
    on_bed = (c < -flat) & (centre <= 0.05)
    return s, float(proj.max() - proj.min()), support, float(mesh.face_areas[on_bed].sum())


@pytest.mark.parametrize("name", ["bunny.stl", "fandisk.stl", "teapot.stl"])
def test_kernel_terms_agree_with_the_slow_path(name):
    from conftest import model_path
    from gcode.mesh import load_mesh

    mesh = load_mesh(model_path(name))
    model = build_model(mesh, PRINTABLE, 12)
    d = np.vstack([random_directions(40, seed=3), np.eye(3), -np.eye(3)])
    exact = model.terms_exact(d)
    fast = model.terms_fast(d)
    for k, row in enumerate(d):
        s, height, support, contact = slow_terms(mesh, row, PRINTABLE)
        assert exact[0, k] == pytest.approx(s, rel=1e-9, abs=1e-9)
        assert exact[1, k] == pytest.approx(height, rel=1e-9)
        assert exact[2, k] == pytest.approx(support, rel=1e-9, abs=1e-6)
        assert exact[3, k] == pytest.approx(contact, rel=1e-12, abs=1e-12)
        assert fast[3, k] == pytest.approx(contact, rel=1e-12, abs=1e-12)
    # the search loop's binned support: close, not exact (a bin that straddles the
    # angle counts whole or not at all; on CAD parts up to ~20 % of the largest value)
    scale = float(np.abs(exact[2]).max())
    assert np.abs(fast[2] - exact[2]).max() <= 0.25 * scale


def test_printable_terms_add_up_and_h_is_the_minimum():
    mesh = table()
    t = evaluate_terms(mesh, [0, 0, 1], 0.2, PRINTABLE)
    coef = coefficients(mesh, PRINTABLE)
    p = PRINTABLE
    assert t.ridge_error_mm3 == pytest.approx(0.1 * RIDGE * mesh.area_mm2, rel=1e-12)
    assert t.time_s == pytest.approx(
        (p.layer_time_s * 30 + p.surface_time_s_mm * mesh.area_mm2
         + p.volume_time_s_mm2 * abs(mesh.volume_mm3) + p.support_time_s_mm2 * 1600 * 25) / 0.2,
        rel=1e-9)
    assert t.objective == pytest.approx(
        p.quality_s_mm3 * (t.volume_error_mm3 + t.ridge_error_mm3) + t.time_s
        + p.support_s_mm3 * t.support_mm3 - p.bed_contact_s_mm2 * min(100.0, 100.0), rel=1e-12)
    assert coef[10] == 1.0 and coefficients(mesh, ObjectiveSettings(form="paper"))[10] == 0.0

"""G-code thumbnails: the part as placed on the bed, as PNG pictures in PrusaSlicer's comments.

Data in: a :class:`gcode.types.PlacedMesh` (bed coordinates) and the sizes of
``gcode.thumbnails``. Data out: the comment lines the writer puts after the
G-code's header paragraph, before any command, and, read back from any G-code
text, the pictures it holds.

The block is PrusaSlicer's (``GCodeThumbnails::export_thumbnails_to_file``),
which OctoPrint's PrusaSlicer Thumbnails plugin, Moonraker (Mainsail, Fluidd,
KlipperScreen), PrusaLink and Prusa's printers read::

    ;
    ; thumbnail begin 48x48 1836
    ; iVBORw0KGgoAAAANSUhEUgAAADAAAAAwCAYAAABXAvmHAAAG... (78 base64 characters a line)
    ; ...
    ; thumbnail end
    ;

``1836`` is the length of the base64 text (the lines joined, without their
``"; "``); one ``;`` line before and after each block, an empty line before
each (:func:`thumbnail_lines`).

How a picture is made (:func:`render_pngs`): the placed mesh is seen
orthographically from above at an angle (:data:`VIEW`), each facet lit by a
Lambert term on its normal, back faces culled on a closed mesh (both sides lit
on an open one), facets long on the picture halved (:func:`split_long_facets`)
so the depth order holds where a big face meets small ones, the facets sorted
far to near and painted in that order (painter's algorithm) with the renderer's
triangle call on a matplotlib Agg canvas ``supersample`` times larger, averaged
down (:func:`box_downsample`), the part centred and scaled to fit, on a
transparent background; matplotlib writes the PNG. Projection, light and order
are computed once for all sizes. A mesh of more than :data:`MAX_FACETS` facets
is first simplified by vertex clustering to about a pixel (:func:`cluster_mesh`),
so the cost stays bounded. Everything is a pure function of the mesh and the
size: the same part gives the same bytes.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import matplotlib.image
import numpy as np
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gcode.thumbnail_format import (BASE64_LINE_CHARS, Thumbnail, ThumbnailFormatError,
                                    png_size, read_thumbnails, thumbnail_block)
from gcode.tolerances import ZERO_LENGTH_MM
from gcode.types import PlacedMesh

__all__ = ["BASE64_LINE_CHARS", "Thumbnail", "ThumbnailFormatError", "png_size",
           "read_thumbnails", "thumbnail_block", "render_png", "render_pngs", "thumbnail_lines"]

DPI = 72.0                      # one point is one pixel
MAX_FACETS = 400_000            # larger meshes are clustered to about a pixel first
SPLIT_BUDGET = 1_000_000        # facets long on the picture are split up to this many


@dataclass(frozen=True)
class View:
    """How the part is seen and lit (one place for the picture's constants)."""

    elevation_deg: float = 35.0      # camera above the bed plane
    azimuth_deg: float = -30.0       # from the front (-Y); negative: from the left
    margin_fraction: float = 0.06    # empty border on each side, of the picture's size
    ambient: float = 0.28            # light on a facet turned away from the lamp
    colour_rgb: tuple[float, float, float] = (0.96, 0.55, 0.16)   # filament orange
    cluster_px: float = 1.0          # simplification cell, in pixels of the picture
    split_px: float = 10.0           # facets longer than this on the picture are split
    supersample: int = 3             # drawn this many times larger, then averaged down


VIEW = View()




def view_axes(view: View = VIEW) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, toward_camera, toward_light): unit (3,) vectors in bed coordinates."""
    el, az = math.radians(view.elevation_deg), math.radians(view.azimuth_deg)
    toward = np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])
    right = np.cross(-toward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, -toward)
    light = toward + 0.6 * up - 0.45 * right          # a lamp above the camera, to its left
    return right, up, toward, light / np.linalg.norm(light)


def cluster_mesh(vertices: np.ndarray, faces: np.ndarray, cell_mm: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering (Rossignac & Borrel): vertices in one cube of side
    ``cell_mm`` become their mean; facets left with fewer than three corners,
    and repeats, are dropped. Winding (so the outward side) is kept.

    vertices : (n, 3) float, faces : (s, 3) int -> ((m, 3) float, (t, 3) int64).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected (n, 3) vertices and (s, 3) faces, got {vertices.shape} "
                         f"and {faces.shape}")
    if not cell_mm > 0 or len(vertices) == 0:
        return vertices, faces
    cells = np.floor((vertices - vertices.min(axis=0)) / cell_mm).astype(np.int64)
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0 ** 62:      # one integer per cell
        key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, cluster = np.unique(key, return_inverse=True)
    else:
        _, cluster = np.unique(cells, axis=0, return_inverse=True)
    cluster = cluster.ravel()
    count = np.bincount(cluster)
    centres = np.stack([np.bincount(cluster, weights=vertices[:, k]) / count
                        for k in range(3)], axis=1)
    mapped = cluster[faces]
    keep = ((mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2])
            & (mapped[:, 0] != mapped[:, 2]))
    mapped = mapped[keep]
    # a facet and its repeats (any rotation of the same corners) once, the first kept
    canonical = _canonical(mapped)
    order = np.lexsort(canonical.T[::-1])          # stable: the first of equal rows first
    rows = canonical[order]
    first = np.r_[True, np.any(rows[1:] != rows[:-1], axis=1)]
    return centres, mapped[np.sort(order[first])]


def split_long_facets(tri: np.ndarray, plane: np.ndarray, max_edge_mm: float,
                      max_count: int = SPLIT_BUDGET) -> tuple[np.ndarray, np.ndarray]:
    """Triangles halved across their longest edge (as seen on ``plane``) until no
    edge there is longer than ``max_edge_mm``, winding kept; each piece's parent.

    tri : (t, 3, 3) float, plane : (2, 3) unit rows (the picture's axes)
    -> ((u, 3, 3) float, (u,) int64 index into ``tri``). Splitting stops once
    the count would pass ``max_count`` (what is left stays whole).
    """
    tri = np.asarray(tri, dtype=np.float64).reshape(-1, 3, 3)
    parent = np.arange(len(tri))
    done_tri, done_parent = [tri[:0]], [parent[:0]]
    total = len(tri)
    while len(tri):
        flat = tri @ np.asarray(plane, dtype=np.float64).T              # (t, 3, 2)
        edge = np.linalg.norm(flat[:, [1, 2, 0]] - flat, axis=2)    # edge k: corner k -> k + 1
        k = np.argmax(edge, axis=1)
        rows = np.arange(len(tri))
        long = edge[rows, k] > max_edge_mm
        if not max_edge_mm > 0 or total + int(long.sum()) > max_count:
            long[:] = False
        done_tri.append(tri[~long])
        done_parent.append(parent[~long])
        if not long.any():
            break
        tri, k, parent = tri[long], k[long], parent[long]
        rows = np.arange(len(tri))
        a, b, c = tri[rows, k], tri[rows, (k + 1) % 3], tri[rows, (k + 2) % 3]
        mid = (a + b) / 2.0
        tri = np.concatenate([np.stack([a, mid, c], axis=1), np.stack([mid, b, c], axis=1)])
        parent = np.concatenate([parent, parent])
        total += len(rows)
    return np.concatenate(done_tri), np.concatenate(done_parent)


def _canonical(faces: np.ndarray) -> np.ndarray:
    """Each facet's corners rotated so the smallest index comes first (winding kept)."""
    start = np.argmin(faces, axis=1)
    idx = (start[:, None] + np.arange(3)[None, :]) % 3
    return np.take_along_axis(faces, idx, axis=1)


def _facets(placed: PlacedMesh, view: View, max_facets: int, pixels_per_mm: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """(corners (t, 3, 2) in mm on the picture plane, RGBA (t, 3, 4)) of the facets to
    paint, far to near. A mesh of more than ``max_facets`` is clustered first to
    cells of ``view.cluster_px`` at ``pixels_per_mm``; facets longer on the picture
    than ``view.split_px`` are split (:func:`split_long_facets`), so that sorting
    by the centre's depth orders what overlaps (a big face next to a recess)."""
    right, up, toward, light = view_axes(view)
    vertices, faces = np.asarray(placed.vertices, np.float64), np.asarray(placed.mesh.faces)
    if len(faces) > max_facets:
        vertices, faces = cluster_mesh(vertices, faces, view.cluster_px / pixels_per_mm)
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    ok = length > 0
    tri, normal = tri[ok], normal[ok] / length[ok, None]
    facing = normal @ toward
    if placed.mesh.is_closed:                 # outward normals (inward if the volume is negative)
        if placed.mesh.volume_mm3 < 0:
            normal, facing = -normal, -facing
        front = facing > 0
        tri, normal = tri[front], normal[front]
    else:                                     # an open shell: light the side we see
        normal = np.where((facing < 0)[:, None], -normal, normal)
    tri, parent = split_long_facets(tri, np.stack([right, up]), view.split_px / pixels_per_mm)
    normal = normal[parent]
    order = np.argsort((tri @ toward).sum(axis=1), kind="stable")   # far first
    tri, normal = tri[order], normal[order]
    lambert = np.clip(normal @ light, 0.0, 1.0)
    colours = np.ones((len(tri), 3, 4))              # every corner of a facet in its colour
    colours[:, :, :3] = ((view.ambient + (1.0 - view.ambient) * lambert)[:, None, None]
                         * np.asarray(view.colour_rgb)[None, None, :])
    return np.stack([tri @ right, tri @ up], axis=2), colours


class _Facets(Artist):
    """Flat-shaded triangles drawn in the order given, by the renderer's Gouraud
    triangle call (one call for all; every corner of a facet has its colour).
    Agg dilates each triangle a little, so no seam shows between neighbours.

    corners_px : (t, 3, 2) float, colours : (t, 3, 4) float RGBA.
    """

    def __init__(self, corners_px: np.ndarray, colours: np.ndarray):
        super().__init__()
        self._corners = corners_px
        self._colours = colours

    def draw(self, renderer) -> None:
        if len(self._corners):
            gc = renderer.new_gc()
            renderer.draw_gouraud_triangles(gc, self._corners, self._colours,
                                            self.axes.transData.frozen())
            gc.restore()


def render_pngs(placed: PlacedMesh, sizes: tuple[tuple[int, int], ...], view: View = VIEW,
                max_facets: int = MAX_FACETS) -> list[bytes]:
    """The placed part as one RGBA PNG (transparent background) per (width, height)
    in pixels; the facets are projected, lit and sorted once for all sizes."""
    sizes = tuple((int(w), int(h)) for w, h in sizes)
    for width_px, height_px in sizes:
        if width_px < 1 or height_px < 1:
            raise ValueError(f"thumbnail size {width_px}x{height_px}: expected positive pixels")
    if not sizes:
        return []
    right, up, _, _ = view_axes(view)
    v = np.asarray(placed.vertices, dtype=np.float64)
    sx, sy = v @ right, v @ up
    span = np.array([max(float(np.ptp(sx)), ZERO_LENGTH_MM),
                     max(float(np.ptp(sy)), ZERO_LENGTH_MM)])
    centre = np.array([(sx.min() + sx.max()) / 2.0, (sy.min() + sy.max()) / 2.0])

    def pixels_per_mm(width_px: int, height_px: int) -> float:
        usable = np.array([width_px, height_px]) * (1.0 - 2.0 * view.margin_fraction)
        return float(np.min(usable / span))

    finest = max(pixels_per_mm(w, h) for w, h in sizes)
    corners, colours = _facets(placed, view, max_facets, finest)
    pictures = []
    ss = view.supersample
    for width_px, height_px in sizes:
        scale = pixels_per_mm(width_px, height_px) * ss
        w, h = width_px * ss, height_px * ss
        figure = Figure(figsize=(w / DPI, h / DPI), dpi=DPI)
        figure.patch.set_alpha(0.0)
        canvas = FigureCanvasAgg(figure)
        axes = figure.add_axes((0.0, 0.0, 1.0, 1.0))
        axes.set_axis_off()
        axes.set_xlim(0.0, w)
        axes.set_ylim(0.0, h)
        axes.add_artist(_Facets((corners - centre) * scale + np.array([w / 2.0, h / 2.0]),
                                colours))
        canvas.draw()
        rgba = box_downsample(np.asarray(canvas.buffer_rgba()), ss)
        out = io.BytesIO()
        matplotlib.image.imsave(out, rgba, format="png", metadata={"Software": None})
        pictures.append(out.getvalue())
    return pictures


def box_downsample(rgba: np.ndarray, factor: int) -> np.ndarray:
    """An (H * factor, W * factor, 4) uint8 straight-alpha picture averaged over
    factor x factor blocks (colours weighted by their alpha) -> (H, W, 4) uint8."""
    if factor == 1:
        return np.ascontiguousarray(rgba)
    rows, cols = rgba.shape[0] // factor, rgba.shape[1] // factor
    px = rgba[:rows * factor, :cols * factor].reshape(rows, factor, cols, factor, 4)
    alpha = px[..., 3:4].astype(np.uint16)
    weighted = px[..., :3] * alpha                                   # <= 255 * 255: uint16
    colour = weighted.sum(axis=3, dtype=np.uint32).sum(axis=1)       # (H, W, 3)
    weight = alpha[..., 0].sum(axis=3, dtype=np.uint32).sum(axis=1)  # (H, W)
    out = np.empty((rows, cols, 4), dtype=np.uint8)
    divisor = np.maximum(weight, 1)[..., None]
    out[..., :3] = (colour + divisor // 2) // divisor
    out[..., 3] = (weight + factor * factor // 2) // (factor * factor)
    return out


def render_png(placed: PlacedMesh, width_px: int, height_px: int, view: View = VIEW) -> bytes:
    """The placed part as one ``width_px`` x ``height_px`` RGBA PNG."""
    return render_pngs(placed, ((width_px, height_px),), view)[0]


def thumbnail_lines(placed: PlacedMesh, sizes: tuple[tuple[int, int], ...],
                    view: View = VIEW) -> list[str]:
    """The G-code comment lines of every picture, in the order of ``sizes``
    (an empty line before each block, as PrusaSlicer writes); [] for no sizes."""
    lines: list[str] = []
    for (width_px, height_px), png in zip(sizes, render_pngs(placed, sizes, view)):
        lines.append("")
        lines.extend(thumbnail_block(png, width_px, height_px))
    return lines

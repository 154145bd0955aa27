"""Mesh intake: a model file in, a validated :class:`gcode.types.Mesh` out.

Binary STL is read here directly (the header count is checked against the
file size before anything is parsed, so a truncated or lying file is refused
at once); ASCII STL, OBJ, PLY and 3MF go through trimesh. Units are mm.

Refused with :class:`InputError` (one line naming the file): missing or empty
file, not a mesh, truncated binary STL, a facet count that disagrees with the
file size, NaN/inf coordinates, zero area or volume, more facets than the cap.
A file that is not what its suffix says is named for what it is, from its
first bytes (:func:`sniff`): "not an STL file: text that is not ASCII STL",
"not an STL file: a PNG image", "not a 3MF file: a ZIP archive without a 3D
model part", ...; a PLY header or a 3MF archive that promises more than the
file or the caps allow is refused before anything is parsed.
Accepted with a warning: open meshes (holes are counted), degenerate and
duplicate facets (dropped), inside-out winding (flipped).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gcode.errors import InputError
from gcode.settings import MeshSettings
from gcode.tolerances import MESH_SIZE_REL
from gcode.types import Mesh, frozen_array

SUFFIXES = (".stl", ".obj", ".ply", ".3mf")

_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])
_STL_HEADER = 84


def load_mesh(path: str | os.PathLike, settings: MeshSettings = MeshSettings(),
              data: bytes | None = None) -> Mesh:
    """Read and validate a model file (``data``: its bytes, read by the
    caller; ``path`` then only names it)."""
    path = Path(path)
    name = path.name
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(f"{name}: unsupported file type {path.suffix or '(none)'!r}; "
                         f"expected one of {', '.join(SUFFIXES)}")
    try:
        size = path.stat().st_size if data is None else len(data)
    except FileNotFoundError:
        raise InputError(f"{name}: no such file") from None
    if size == 0:
        raise InputError(f"{name}: empty file (0 bytes)")
    if size > settings.max_file_size_mb * 1024 * 1024:
        raise InputError(f"{name}: file is {size / 1048576:.1f} MB, above the "
                         f"{settings.max_file_size_mb:g} MB cap (mesh.max_file_size_mb)")
    try:
        data = path.read_bytes() if data is None else data
    except OSError as exc:
        raise InputError(f"{name}: cannot read: {exc.strerror or exc}") from None
    if suffix == ".stl":
        triangles = _read_stl(name, data, settings)
    else:
        _check_kind(name, data, suffix, settings)
        triangles = _read_with_trimesh(name, data, suffix, settings)
    return mesh_from_triangles(name, triangles, settings)


# (first bytes, what the file is): files that are obviously not a model
_MAGIC = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"GIF87a", "a GIF image"),
    (b"GIF89a", "a GIF image"),
    (b"%PDF-", "a PDF document"),
    (b"%!PS", "a PostScript document"),
    (b"PK\x03\x04", "a ZIP archive"),
    (b"PK\x05\x06", "a ZIP archive (empty)"),
    (b"\x1f\x8b", "a gzip archive"),
    (b"\xfd7zXZ\x00", "an xz archive"),
    (b"7z\xbc\xaf\x27\x1c", "a 7-Zip archive"),
    (b"Rar!\x1a\x07", "a RAR archive"),
    (b"\x7fELF", "an ELF executable"),
    (b"\xd0\xcf\x11\xe0\xa1\xb1\x1a\xe1", "an MS Office document"),
    (b"glTF", "a binary glTF model (export it as STL or 3MF)"),
    (b"Kaydara FBX Binary", "an FBX model (export it as STL or 3MF)"),
    (b"ISO-10303-21;", "a STEP file (CAD: export it as STL or 3MF)"),
)
_TEXT_MAGIC = (
    ("<!doctype html", "an HTML page"),
    ("<html", "an HTML page"),
    ("<?xml", "an XML document"),
    ("<svg", "an SVG image"),
)
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")


def is_text(data: bytes) -> bool:
    """Whether ``data`` reads as text: no NUL byte and UTF-8 in its first 64 KiB
    (a character cut at the end of that window is allowed)."""
    head = data[:65536]
    if b"\0" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        return exc.start >= len(head) - 3 and len(head) == 65536
    return True


def sniff(data: bytes) -> str | None:
    """What a file obviously is, from its first bytes ("a PNG image", "a ZIP
    archive", "an HTML page", ...), or ``None`` when nothing is recognised."""
    for magic, what in _MAGIC:
        if data.startswith(magic):
            return what
    if is_text(data):
        start = data[:256].lstrip(b"\xef\xbb\xbf \t\r\n").decode("utf-8", "replace").lower()
        for magic, what in _TEXT_MAGIC:
            if start.startswith(magic):
                return what
    return None


def _first_line(data: bytes) -> str:
    line = data.lstrip()[:200].splitlines()[0] if data.strip() else b""
    return repr(line.decode("utf-8", "replace")[:40])


def _check_kind(name: str, data: bytes, suffix: str, settings: MeshSettings) -> None:
    """Refuse a .obj/.ply/.3mf that obviously is something else, naming what it
    is, and a PLY header or 3MF archive promising more than the caps allow."""
    what = sniff(data)
    label = {".obj": "an OBJ", ".ply": "a PLY", ".3mf": "a 3MF"}[suffix]
    if suffix == ".3mf":
        if not data.startswith(_ZIP_MAGIC):
            kind = what or ("text" if is_text(data) else "binary data")
            raise InputError(f"{name}: not a 3MF file: {kind} (a 3MF file is a ZIP archive)")
        _check_3mf(name, data, settings)
        return
    if what is not None:
        raise InputError(f"{name}: not {label} file: {what}")
    if suffix == ".obj" and not is_text(data):
        raise InputError(f"{name}: not an OBJ file: binary data (OBJ is a text format)")
    if suffix == ".ply":
        _check_ply_header(name, data, settings)


def _check_3mf(name: str, data: bytes, settings: MeshSettings) -> None:
    import io
    import zipfile

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            infos = archive.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError, EOFError) as exc:
        raise InputError(f"{name}: not a 3MF file: a broken ZIP archive ({exc})") from None
    models = [i for i in infos if i.filename.lower().endswith(".model")]
    if not models:
        listed = ", ".join(i.filename for i in infos[:3]) or "nothing"
        raise InputError(f"{name}: not a 3MF file: a ZIP archive without a 3D model part "
                         f"(3D/3dmodel.model); it holds {listed}"
                         + (f" and {len(infos) - 3} more" if len(infos) > 3 else ""))
    unpacked = sum(i.file_size for i in infos)
    if unpacked > settings.max_file_size_mb * 1024 * 1024:
        raise InputError(f"{name}: 3MF unpacks to {unpacked / 1048576:.1f} MB, above the "
                         f"{settings.max_file_size_mb:g} MB cap (mesh.max_file_size_mb)")


# bytes per item of a binary PLY property type
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_ply_header(name: str, data: bytes, settings: MeshSettings) -> None:
    """A PLY starts with a ``ply`` line and a header up to ``end_header``; its
    element counts must fit the file (each vertex/face takes at least one byte
    or line) and the facet cap, so a lying header is refused before trimesh
    allocates for it."""
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        kind = "text" if is_text(data) else "binary data"
        raise InputError(f"{name}: not a PLY file: {kind} without the 'ply' header line "
                         f"(starts {_first_line(data)})")
    end = data.find(b"end_header", 0, 65536)
    if end < 0:
        raise InputError(f"{name}: PLY header has no end_header line in its first 64 KiB")
    header = data[:end].decode("ascii", "replace").split("\n")
    body = len(data) - end
    binary = any(line.split()[:2] in (["format", "binary_little_endian"],
                                      ["format", "binary_big_endian"]) for line in header)
    # per element: name, count, at least how many bytes one item takes (binary:
    # a scalar its size, a list its count; text: a digit and a blank per property)
    elements: list[list] = []
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(f"{name}: PLY header line {line.strip()[:60]!r}: expected "
                                 "'element NAME COUNT'")
            elements.append([words[1], int(words[2]), 0])
        elif words[:1] == ["property"] and elements:
            kind = words[2] if words[1:2] == ["list"] and len(words) > 2 else \
                (words[1] if len(words) > 1 else "")
            elements[-1][2] += _PLY_SIZES.get(kind, 1) if binary else 2
    for element, count, item_bytes in elements:
        if element == "face":
            _check_cap(name, count, settings)
        need = count * max(item_bytes, 1)
        if need > body:
            raise InputError(f"{name}: truncated PLY: header says {count} {element} elements "
                             f"(at least {need} bytes) but {body} bytes follow it")


def _read_stl(name: str, data: bytes, settings: MeshSettings) -> np.ndarray:
    size = len(data)
    head = data[:1024].lstrip()
    looks_ascii = head[:5].lower() == b"solid" and (b"facet" in data[:4096] or size < _STL_HEADER)
    if size >= _STL_HEADER:
        count = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        expected = _STL_HEADER + 50 * count
        if expected == size and not (looks_ascii and count == 0):
            _check_cap(name, count, settings)
            records = np.frombuffer(data, dtype=_STL_RECORD, count=count, offset=_STL_HEADER)
            with np.errstate(invalid="ignore"):      # NaNs are refused below, by name
                return records["vertices"].astype(np.float64)
    if looks_ascii:
        return _read_with_trimesh(name, data, ".stl", settings)
    what = sniff(data)
    if what is not None:
        raise InputError(f"{name}: not an STL file: {what}")
    if is_text(data):
        raise InputError(f"{name}: not an STL file: text that is not ASCII STL "
                         f"(starts {_first_line(data)}; ASCII STL starts 'solid' and "
                         f"holds facets)")
    if size < _STL_HEADER:
        raise InputError(f"{name}: not a mesh: {size} bytes is too short for a binary STL "
                         f"(84-byte header) and it is not ASCII STL")
    if count == 0:
        raise InputError(f"{name}: binary STL header says 0 facets")
    if expected > size:
        have = (size - _STL_HEADER) // 50
        raise InputError(f"{name}: truncated binary STL: header says {count} facets "
                         f"({expected} bytes) but the file has {size} bytes ({have} whole facets)")
    raise InputError(f"{name}: facet count {count} in the binary STL header disagrees with the "
                     f"file size ({size} bytes; {count} facets need {expected})")


def _check_cap(name: str, count: int, settings: MeshSettings) -> None:
    if count > settings.max_facets:
        raise InputError(f"{name}: {count} facets, above the cap of {settings.max_facets} "
                         f"(mesh.max_facets)")


def _read_with_trimesh(name: str, data: bytes, suffix: str, settings: MeshSettings) -> np.ndarray:
    import io
    import trimesh

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=suffix.lstrip("."), force="mesh",
                              process=False)
    except Exception as exc:  # trimesh raises many kinds for bad files
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{name}: not a mesh: {reason[:200]}") from None
    faces = getattr(loaded, "faces", None)
    vertices = getattr(loaded, "vertices", None)
    if faces is None or vertices is None or len(faces) == 0:
        raise InputError(f"{name}: not a mesh: no triangles found")
    faces = np.asarray(faces)
    vertices = np.asarray(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise InputError(f"{name}: not a mesh: vertices are not 3-D points "
                         f"(shape {vertices.shape})")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise InputError(f"{name}: not a mesh: facets are not triangles (shape {faces.shape})")
    _check_cap(name, len(faces), settings)
    faces = faces.astype(np.int64)
    bad = (faces < 0) | (faces >= len(vertices))
    if bad.any():
        raise InputError(f"{name}: not a mesh: facet {int(np.flatnonzero(bad.any(axis=1))[0])} "
                         f"refers to vertex {int(faces[bad][0])} of {len(vertices)}")
    return vertices.astype(np.float64)[faces]


def mesh_from_triangles(name: str, triangles: np.ndarray,
                        settings: MeshSettings = MeshSettings()) -> Mesh:
    """Validate triangle soup ``(s, 3, 3) float`` into a :class:`Mesh`.

    Identical vertex coordinates are merged, degenerate and duplicate facets
    dropped, and the winding of a closed inside-out mesh flipped.
    """
    triangles = np.asarray(triangles, dtype=np.float64)
    if triangles.ndim != 3 or triangles.shape[1:] != (3, 3):
        raise ValueError(f"triangles must be (s, 3, 3), got {triangles.shape}")
    if len(triangles) == 0:
        raise InputError(f"{name}: not a mesh: no triangles found")
    _check_cap(name, len(triangles), settings)
    finite = np.isfinite(triangles).all(axis=(1, 2))
    if not finite.all():
        bad = int((~finite).sum())
        raise InputError(f"{name}: {bad} facets have NaN or infinite coordinates")

    warnings: list[str] = []
    vertices, inverse = merge_vertices(triangles.reshape(-1, 3), settings.merge_tolerance_mm)
    faces = inverse.reshape(-1, 3)

    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                     vertices[faces[:, 2]] - vertices[faces[:, 0]])
    doubled = np.linalg.norm(cross, axis=1)
    scale = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0
    repeated = ((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
                | (faces[:, 0] == faces[:, 2]))
    degenerate = repeated | (doubled <= (scale * MESH_SIZE_REL) ** 2)
    if degenerate.all():
        raise InputError(f"{name}: zero surface area: all {len(faces)} facets are degenerate")
    keys = np.ascontiguousarray(np.sort(faces, axis=1))
    if len(vertices) <= 1 << 21:                  # three 21-bit indices in one int64
        _, first = np.unique((keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2],
                             return_index=True)
    else:
        _, first = np.unique(keys.view(np.dtype((np.void, 24))).ravel(), return_index=True)
    duplicate = np.ones(len(faces), dtype=bool)
    duplicate[first] = False
    duplicate &= ~degenerate
    keep = ~(degenerate | duplicate)
    if degenerate.any():
        warnings.append(f"{int(degenerate.sum())} degenerate facets dropped")
    if duplicate.any():
        warnings.append(f"{int(duplicate.sum())} duplicate facets dropped")
    faces = faces[keep]
    cross = cross[keep]
    doubled = doubled[keep]

    used = np.unique(faces)
    if len(used) != len(vertices):
        remap = np.full(len(vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        vertices = vertices[used]
        faces = remap[faces]

    extents = np.ptp(vertices, axis=0)
    if (extents <= scale * MESH_SIZE_REL).any() or scale == 0.0:
        raise InputError(f"{name}: zero volume: the model is flat "
                         f"({extents[0]:.3g} x {extents[1]:.3g} x {extents[2]:.3g} mm)")

    boundary_edges, holes, consistent = _edge_report(faces)
    is_closed = boundary_edges == 0 and consistent
    volume = float(np.einsum("ij,ij->i", vertices[faces[:, 0]], cross).sum() / 6.0)
    if is_closed:
        if abs(volume) <= MESH_SIZE_REL * scale ** 3:
            raise InputError(f"{name}: zero volume: the closed surface encloses nothing")
        if volume < 0:
            faces = faces[:, ::-1].copy()
            cross = -cross
            volume = -volume
            warnings.append("inside-out mesh: facet winding flipped")
    else:
        if boundary_edges:
            warnings.append(f"open mesh: {holes} holes ({boundary_edges} boundary edges)")
        if not consistent:
            warnings.append("inconsistent facet winding or non-manifold edges")
        volume = abs(volume)

    normals = cross / doubled[:, None]
    return Mesh(name=name, vertices=frozen_array(vertices), faces=frozen_array(faces),
                face_normals=frozen_array(normals), face_areas=frozen_array(doubled / 2.0),
                is_closed=bool(is_closed), volume_mm3=volume, warnings=tuple(warnings))


def merge_vertices(points: np.ndarray, tolerance_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge ``(m, 3)`` points closer than ``tolerance_mm``.

    Returns ``(vertices (n, 3), inverse (m,) int64)`` with
    ``vertices[inverse]`` ~= ``points``. Exact duplicates are merged by a
    byte-level unique; near ones (float32 round-off in STL exports) by a
    k-d tree over the unique points, joined transitively.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    points = np.ascontiguousarray(points, dtype=np.float64)
    points = points + 0.0  # folds -0.0 into 0.0 so the byte compare sees them equal
    # the points in the order of their bytes (np.unique's on a row of 24 bytes, so the
    # vertices come out as they always have): each coordinate's 8 little-endian bytes
    # compare as the byte-swapped uint64, and a lexsort of three is faster than a
    # sort of 24-byte records
    words = points.view(np.uint64).reshape(-1, 3).byteswap()
    order = np.lexsort((words[:, 2], words[:, 1], words[:, 0]))
    ordered = words[order]
    new = np.r_[True, (ordered[1:] != ordered[:-1]).any(axis=1)]
    first = order[new]                            # lexsort is stable: first occurrences
    inverse = np.empty(len(points), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    unique = points[first]
    if tolerance_mm <= 0 or len(unique) < 2:
        return unique, inverse
    from scipy.spatial import cKDTree

    pairs = cKDTree(unique).query_pairs(tolerance_mm, output_type="ndarray")
    if len(pairs) == 0:
        return unique, inverse
    n = len(unique)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    # representative: the first unique point of each component
    order = np.argsort(label, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(label[order]) != 0])
    representative = order[starts]
    return unique[representative], label[inverse].astype(np.int64)


def _edge_report(faces: np.ndarray) -> tuple[int, int, bool]:
    """(boundary edge count, hole count, every interior edge used twice with
    opposite directions)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    n = int(faces.max()) + 1
    codes, inverse, counts = np.unique(undirected[:, 0] * n + undirected[:, 1],
                                       return_inverse=True, return_counts=True)
    uniq = np.stack([codes // n, codes % n], axis=1)
    inverse = inverse.ravel()
    forward = directed[:, 0] < directed[:, 1]
    # per undirected edge: how many of its uses run low->high
    forward_uses = np.bincount(inverse, weights=forward, minlength=len(uniq))
    interior = counts == 2
    consistent = bool((counts <= 2).all() and (forward_uses[interior] == 1).all())
    boundary = uniq[counts == 1]
    if len(boundary) == 0:
        return 0, 0, consistent
    nodes, local = np.unique(boundary, return_inverse=True)
    local = local.reshape(-1, 2)
    graph = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])),
                       shape=(len(nodes), len(nodes)))
    holes, _ = connected_components(graph, directed=False)
    return int(len(boundary)), int(holes), consistent


def mesh_from_trimesh(name: str, tm, settings: MeshSettings = MeshSettings()) -> Mesh:
    """Wrap a ``trimesh.Trimesh`` (tests build closed-form shapes this way)."""
    vertices = np.asarray(tm.vertices, dtype=np.float64)
    faces = np.asarray(tm.faces, dtype=np.int64)
    return mesh_from_triangles(name, vertices[faces], settings)


def close_holes(mesh: Mesh) -> Mesh:
    """A copy of an open mesh with each hole capped by a fan of facets around
    the centroid of its boundary loop, so that every cross-section is closed
    (the bunny's scanned base). A hole whose boundary is not a simple cycle
    (a non-manifold boundary vertex) is left open. Closed meshes come back as
    they are.
    """
    if mesh.is_closed:
        return mesh
    faces = np.asarray(mesh.faces)
    n = len(mesh.vertices)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    code = directed[:, 0] * n + directed[:, 1]
    twin = directed[:, 1] * n + directed[:, 0]
    boundary = directed[~np.isin(code, twin)]             # directed edges with no twin
    if len(boundary) == 0:
        return mesh
    starts, counts = np.unique(boundary[:, 0], return_counts=True)
    successor = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    branching = set(starts[counts > 1].tolist())
    centres, caps, seen = [], [], set()
    for start in successor:
        if start in seen or start in branching:
            continue
        loop, v = [], start
        while v not in seen and v in successor and v not in branching:
            seen.add(v)
            loop.append(v)
            v = successor[v]
        if v != start or len(loop) < 3:
            continue
        ring = np.array(loop, dtype=np.int64)
        centre_index = n + len(centres)
        centres.append(mesh.vertices[ring].mean(axis=0))
        # the boundary runs a -> b on the existing facets; the cap runs b -> a
        caps.append(np.stack([np.roll(ring, -1), ring, np.full(len(ring), centre_index)], axis=1))
    if not caps:
        return mesh
    vertices = np.vstack([mesh.vertices, np.array(centres)])
    cap_faces = np.vstack(caps)
    cross = np.cross(vertices[cap_faces[:, 1]] - vertices[cap_faces[:, 0]],
                     vertices[cap_faces[:, 2]] - vertices[cap_faces[:, 0]])
    doubled = np.linalg.norm(cross, axis=1)
    keep = doubled > 0
    cap_faces, cross, doubled = cap_faces[keep], cross[keep], doubled[keep]
    all_faces = np.vstack([faces, cap_faces])
    boundary_edges, holes, consistent = _edge_report(all_faces)
    volume = float(np.einsum("ij,ij->i", vertices[all_faces[:, 0]],
                             np.cross(vertices[all_faces[:, 1]] - vertices[all_faces[:, 0]],
                                      vertices[all_faces[:, 2]] - vertices[all_faces[:, 0]])).sum() / 6.0)
    warnings = tuple(w for w in mesh.warnings if not w.startswith("open mesh")) + (
        f"{len(caps)} holes capped for slicing ({len(cap_faces)} facets added)",)
    if boundary_edges:
        warnings += (f"open mesh: {holes} holes left ({boundary_edges} boundary edges)",)
    return Mesh(name=mesh.name, vertices=frozen_array(vertices), faces=frozen_array(all_faces),
                face_normals=frozen_array(np.vstack([mesh.face_normals,
                                                     cross / doubled[:, None]])),
                face_areas=frozen_array(np.concatenate([mesh.face_areas, doubled / 2.0])),
                is_closed=bool(boundary_edges == 0 and consistent), volume_mm3=abs(volume),
                warnings=warnings)

"""Loading, validating and upsampling object meshes.

Meshes are triangle meshes in model millimetres (BOP ``models/obj_XXXXXX.ply``, or any file that
trimesh reads).  Every failure is a ``ValueError`` that names the file and the problem.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Attributes:
      vertices: (N, 3) float64, mm.
      faces: (F, 3) int64 vertex indices.
      vertex_colors: (N, 3) uint8 RGB, or None when the file has none (texture-only models).
      source: the file it came from ("" for meshes built in code).
      dropped_vertices: vertices of the file that no face used (left out by :func:`load_mesh`).
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    source: str = ""
    dropped_vertices: int = 0

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas in the square of the vertex unit."""
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def validate(mesh: Mesh) -> Mesh:
    """Check that ``mesh`` is a usable triangle mesh; raise ValueError naming its source
    otherwise."""
    name = mesh.source or "<mesh>"
    v, f = mesh.vertices, mesh.faces
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name}: vertices must have shape (N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(
            f"{name}: faces must be triangles with shape (F, 3), got {f.shape}; "
            "triangulate the mesh first"
        )
    if v.shape[0] == 0 or f.shape[0] == 0:
        raise ValueError(f"{name}: empty mesh ({v.shape[0]} vertices, {f.shape[0]} faces)")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: {int((~np.isfinite(v)).any(1).sum())} vertices are NaN or inf")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(
            f"{name}: face indices out of range [0, {v.shape[0]}): min {f.min()}, max {f.max()}"
        )
    areas = face_areas(v, f)
    if not np.any(areas > 0):
        raise ValueError(f"{name}: degenerate mesh, every one of its {f.shape[0]} faces has "
                         "zero area")
    extent = v.max(0) - v.min(0)
    if np.count_nonzero(extent > 0) < 2:
        raise ValueError(f"{name}: degenerate mesh, its vertices span {extent.tolist()} mm")
    return mesh


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh (mm) with trimesh, keeping the file's vertex order.

    Coincident vertices (split in the file only because of UV seams or normals) are merged, so
    that every surface point is one vertex of the encoding; vertices no face uses (stray points,
    e.g. of a scanned table) are dropped and counted in ``dropped_vertices``, since they are not
    on the surface.  Degenerate (zero-area) faces are kept: they never render, and dropping them
    would change face indices.

    Raises:
      ValueError: the file is missing, unreadable, not a triangle mesh, empty or degenerate.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise ValueError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(loaded, trimesh.Trimesh):
        raise ValueError(f"{path}: not a triangle mesh (trimesh returned {type(loaded).__name__})")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3) if len(loaded.faces) else (
        np.zeros((0, 3), np.int64)
    )
    colors = None
    visual = loaded.visual
    if getattr(visual, "kind", None) == "vertex":
        vc = np.asarray(visual.vertex_colors)
        if vc.shape[0] == vertices.shape[0]:
            colors = vc[:, :3].astype(np.uint8)
    mesh = validate(Mesh(vertices, faces, colors, path))
    return drop_unreferenced(merge_coincident(mesh))


def drop_unreferenced(mesh: Mesh) -> Mesh:
    """The mesh without the vertices no face uses (order kept, faces re-indexed)."""
    used = np.zeros(mesh.num_vertices, bool)
    used[mesh.faces.reshape(-1)] = True
    if used.all():
        return mesh
    new_index = np.cumsum(used) - 1
    colors = None if mesh.vertex_colors is None else mesh.vertex_colors[used]
    return Mesh(mesh.vertices[used], new_index[mesh.faces], colors, mesh.source,
                mesh.dropped_vertices + int((~used).sum()))


def diameter(vertices: np.ndarray) -> float:
    """The largest distance between two vertices (over the convex hull's vertices)."""
    v = np.asarray(vertices, np.float64)
    if len(v) > 50:
        try:
            from scipy.spatial import ConvexHull

            v = v[ConvexHull(v).vertices]
        except Exception:  # flat or degenerate point sets: all vertices, in chunks
            pass
    best = 0.0
    for i in range(0, len(v), 1000):
        d = ((v[i:i + 1000, None] - v[None]) ** 2).sum(-1).max()
        best = max(best, float(d))
    return float(np.sqrt(best))


def check_size(mesh: Mesh, expected_diameter: float | None = None, where: str = "") -> float:
    """The mesh's diameter (mm); a ValueError naming the file when it looks like metres
    (under 5 mm) or disagrees with ``expected_diameter`` (models_info.json) by over 10 %."""
    name = where or mesh.source or "<mesh>"
    d = diameter(mesh.vertices)
    if d < 5.0:
        raise ValueError(f"{name}: the model is {d:.3g} across; zebrajax works in millimetres "
                         "(BOP's unit): is it in metres? Scale it by 1000")
    if expected_diameter is not None and abs(d - expected_diameter) > 0.1 * expected_diameter:
        raise ValueError(f"{name}: the mesh's diameter is {d:.1f} mm but models_info.json says "
                         f"{expected_diameter:.1f} mm (over 10 % apart): a wrong file or unit?")
    return d


def merge_coincident(mesh: Mesh) -> Mesh:
    """Merge vertices with bit-identical coordinates; faces are re-indexed, order kept."""
    uniq, first, inverse = np.unique(mesh.vertices, axis=0, return_index=True, return_inverse=True)
    if uniq.shape[0] == mesh.num_vertices:
        return mesh
    # Keep the order of first appearance so vertex ids stay close to the file's.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    new_index = rank[inverse.reshape(-1)]
    colors = None if mesh.vertex_colors is None else mesh.vertex_colors[first[order]]
    return Mesh(uniq[order], new_index[mesh.faces], colors, mesh.source)


def subdivide_midpoint(mesh: Mesh) -> Mesh:
    """One level of edge-midpoint subdivision: every triangle becomes four, the shape is unchanged.

    New vertices are the midpoints of the unique edges (colours averaged), appended after the old
    vertices, so old vertex ids are kept.
    """
    v, f = mesh.vertices, mesh.faces
    n = v.shape[0]
    # The three edges of every face, as sorted vertex pairs: (F, 3, 2).
    edges = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1)
    edges_sorted = np.sort(edges, axis=2).reshape(-1, 2)
    # One int64 key per edge: a 1-D unique is much faster than a row-wise one.
    keys = edges_sorted[:, 0] * np.int64(n) + edges_sorted[:, 1]
    ukeys, inverse = np.unique(keys, return_inverse=True)
    uniq = np.stack([ukeys // n, ukeys % n], axis=1)
    mids = 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])
    m = (n + inverse.reshape(-1, 3))  # (F, 3): midpoint of edge (0,1), (1,2), (2,0)
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    mab, mbc, mca = m[:, 0], m[:, 1], m[:, 2]
    new_faces = np.concatenate(
        [
            np.stack([a, mab, mca], 1),
            np.stack([mab, b, mbc], 1),
            np.stack([mca, mbc, c], 1),
            np.stack([mab, mbc, mca], 1),
        ]
    )
    colors = None
    if mesh.vertex_colors is not None:
        cm = (mesh.vertex_colors[uniq[:, 0]].astype(np.uint16)
              + mesh.vertex_colors[uniq[:, 1]]) // 2
        colors = np.concatenate([mesh.vertex_colors, cm.astype(np.uint8)])
    return Mesh(np.concatenate([v, mids]), new_faces, colors, mesh.source)


def upsample(mesh: Mesh, min_vertices: int) -> tuple[Mesh, int]:
    """Midpoint-subdivide until the mesh has more than ``min_vertices`` vertices.

    Returns:
      (mesh, number of subdivision rounds applied).
    """
    rounds = 0
    while mesh.num_vertices <= min_vertices:
        before = mesh.num_vertices
        mesh = subdivide_midpoint(mesh)
        rounds += 1
        if mesh.num_vertices == before:  # cannot happen for a validated mesh; guard anyway
            raise ValueError(f"{mesh.source or '<mesh>'}: subdivision added no vertices")
    return mesh, rounds

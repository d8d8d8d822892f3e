"""Hierarchical balanced 2-means surface encoding (ZebraPose §3.1) and its ``.npz`` file format.

Offline, the (upsampled) vertices of an object are split ``bits`` times.  Level 0 is one group
holding every vertex; at each level every group is cut into two halves whose sizes differ by at
most one, and group ``g`` of level ``i`` becomes groups ``2g`` and ``2g + 1`` of level ``i + 1``.
After ``bits`` levels the group index of a vertex *is* its code, with the first split as the MSB.

One split of a group (all groups of a level are processed at once, with NumPy segment operations;
there is no Python loop over groups):

1. k-means++ seeding with K = 2: the first centre is a uniformly drawn point, the second is drawn
   with probability proportional to the squared distance to the first;
2. ``lloyd_iters`` Lloyd iterations (stopping early once no centre moves);
3. balancing: with the final centres fixed, the ``floor(n/2)`` points with the smallest
   ``d0 - d1`` (squared distances to centre 0 and 1) form class 0 and the rest class 1.  This is the
   size-constrained assignment of least total squared distance: a point moved to the other class
   is one whose cost grows least.  Ties are broken by vertex index.

Differences from the official C++ tool (``Generate_Mesh_with_GT_Color.cpp``), on purpose:
float sort keys instead of int-truncated squared distances, the least-cost move instead of "the
points nearest to the other centre in absolute distance", one seeded NumPy generator instead of
OpenCV's global RNG, and one k-means attempt instead of three: the splits are balanced to within
one vertex and reproducible from the seed alone.

The 3D point of a code prefix (``centers_j``) is the mean of the vertices of its group, i.e. the
paper's vertex-group centroid; coarse prefixes are therefore properly weighted by leaf size,
unlike the official ``--ignore_bit`` table (unweighted mean of leaf points).
"""

from __future__ import annotations

import dataclasses
import io
import os
import time

import numpy as np

from zebrajax import storage
from zebrajax.surface import codes as codes_lib
from zebrajax.surface import meshes

FORMAT_VERSION = 1
DEFAULT_BITS = 16


# --------------------------------------------------------------------------------------------
# The algorithm.
# --------------------------------------------------------------------------------------------


def _segment_sum(values: np.ndarray, gid: np.ndarray, num_groups: int) -> np.ndarray:
    """Sum rows of ``values`` (N,) or (N, k) per group id (N,) -> (G,) or (G, k)."""
    if values.ndim == 1:
        return np.bincount(gid, weights=values, minlength=num_groups)
    return np.stack(
        [np.bincount(gid, weights=values[:, k], minlength=num_groups)
         for k in range(values.shape[1])],
        axis=1,
    )


def _prefer_one(pts: np.ndarray, gid: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """(N,) d0 - d1, the squared distance to the group's centre 0 minus that to its centre 1."""
    w = 2.0 * (c1 - c0)  # (G, 3)
    b = np.sum(c0 * c0, axis=1) - np.sum(c1 * c1, axis=1)  # (G,)
    return np.einsum("ij,ij->i", pts, w[gid]) + b[gid]


def _split_level(
    pts: np.ndarray,
    starts: np.ndarray,
    sizes: np.ndarray,
    vertex_ids: np.ndarray,
    rng: np.random.Generator,
    lloyd_iters: int,
    tol: float,
) -> np.ndarray:
    """Balanced 2-means split of every group of one level.

    Args:
      pts: (N, 3) float64 points, ordered so that each group is a contiguous run.
      starts, sizes: (G,) run start and length of each group (every size >= 2).
      vertex_ids: (N,) original vertex index of each row (the tie-breaker).
      rng: the level's random generator.
      lloyd_iters: maximum number of Lloyd iterations.
      tol: stop once no centre moves by more than this (mm).
    Returns:
      (N,) permutation of the rows: within each group the class-0 points first (``sizes // 2`` of
      them), then the class-1 points.  Groups stay in place.
    """
    num_groups = starts.shape[0]
    gid = np.repeat(np.arange(num_groups), sizes)

    # k-means++ seeding with K = 2.
    first = starts + np.minimum((rng.random(num_groups) * sizes).astype(np.int64), sizes - 1)
    c0 = pts[first]
    d2 = np.sum((pts - c0[gid]) ** 2, axis=1)
    csum = np.cumsum(d2)
    before = csum[starts] - d2[starts]
    totals = csum[starts + sizes - 1] - before
    target = before + rng.random(num_groups) * totals
    second = np.searchsorted(csum, target, side="right")
    second = np.clip(second, starts, starts + sizes - 1)
    second = np.where(totals > 0, second, first)  # all points equal: both centres coincide
    c1 = pts[second]

    # Lloyd iterations.  The assignment only needs the sign of
    #   d0 - d1 = |p - c0|^2 - |p - c1|^2 = 2 p.(c1 - c0) + |c0|^2 - |c1|^2,
    # which is linear in p: one dot product per point instead of two squared distances.
    sum_all = np.add.reduceat(pts, starts, axis=0)
    for _ in range(lloyd_iters):
        is1 = (_prefer_one(pts, gid, c0, c1) > 0).astype(np.float64)
        n1 = np.add.reduceat(is1, starts)
        n0 = sizes - n1
        s1 = np.add.reduceat(pts * is1[:, None], starts, axis=0)
        s0 = sum_all - s1
        new_c0 = np.where(n0[:, None] > 0, s0 / np.maximum(n0, 1)[:, None], c0)
        new_c1 = np.where(n1[:, None] > 0, s1 / np.maximum(n1, 1)[:, None], c1)
        shift = max(np.abs(new_c0 - c0).max(), np.abs(new_c1 - c1).max())
        c0, c1 = new_c0, new_c1
        if shift <= tol:
            break

    # Balancing: class 0 = the floor(n/2) points that prefer centre 0 the most, i.e. with the
    # smallest d0 - d1.  lexsort's last key is the primary one; gid is already sorted, so groups
    # stay in place; exact ties are broken by vertex id.
    delta = _prefer_one(pts, gid, c0, c1)
    return np.lexsort((vertex_ids, delta, gid))


def hierarchical_balanced_2means(
    points: np.ndarray, bits: int = DEFAULT_BITS, seed: int = 0, lloyd_iters: int = 10
) -> np.ndarray:
    """Group ids of every point at every level of the hierarchy.

    Args:
      points: (N, 3) vertices in mm, N >= 2**bits (so that no leaf group is empty).
      bits: number of levels d.
      seed: seeds the only random generator used; the result is a pure function of the inputs.
      lloyd_iters: maximum Lloyd iterations per split.
    Returns:
      (bits, N) uint32: row ``i`` holds the group id in [0, 2**(i+1)) of each point after split
      ``i + 1``; the last row is the ``bits``-bit code.  ``row[i + 1] >> 1 == row[i]`` holds.
    """
    bits = codes_lib.check_bits(bits)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    n = points.shape[0]
    if n < 2**bits:
        raise ValueError(
            f"{n} points cannot fill 2**{bits} = {2**bits} non-empty groups; "
            "upsample the mesh first (zebrajax.surface.meshes.upsample)"
        )
    extent = float(np.ptp(points, axis=0).max()) if n else 0.0
    tol = 1e-9 * max(extent, 1.0)
    rng = np.random.default_rng(seed)
    order = np.arange(n)  # row -> vertex id
    pts = points.copy()
    starts = np.zeros(1, np.int64)
    sizes = np.array([n], np.int64)
    levels = np.empty((bits, n), np.uint32)
    for level in range(bits):
        perm = _split_level(pts, starts, sizes, order, rng, lloyd_iters, tol)
        order = order[perm]
        pts = pts[perm]
        sizes = np.stack([sizes // 2, sizes - sizes // 2], axis=1).reshape(-1)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        levels[level, order] = np.repeat(np.arange(sizes.shape[0], dtype=np.uint32), sizes)
    return levels


def face_codes_from_vertex_codes(faces: np.ndarray, vertex_codes: np.ndarray) -> np.ndarray:
    """The paper's face rule: the code two corners share, else the first corner's.

    Args:
      faces: (F, 3) vertex indices.
      vertex_codes: (N,) codes.
    Returns:
      (F,) codes: c0 if c0 == c1 or c0 == c2; else c1 if c1 == c2; else c0.
    """
    c = vertex_codes[faces]
    c0, c1, c2 = c[:, 0], c[:, 1], c[:, 2]
    return np.where((c0 != c1) & (c0 != c2) & (c1 == c2), c1, c0)


def prefix_centers(vertices: np.ndarray, vertex_codes: np.ndarray, bits: int) -> list[np.ndarray]:
    """Mean vertex of every code prefix.

    Returns:
      ``[centers_1, ..., centers_bits]`` with ``centers_j`` of shape (2**j, 3), float64 mm: row k is
      the mean of the vertices whose code starts with the j-bit prefix k.
    Raises:
      ValueError: some group is empty (its mean would be NaN).
    """
    bits = codes_lib.check_bits(bits)
    num = 2**bits
    codes = np.asarray(vertex_codes, dtype=np.int64)
    sums = _segment_sum(np.asarray(vertices, np.float64), codes, num)
    counts = np.bincount(codes, minlength=num).astype(np.float64)
    if counts.shape[0] != num:
        raise ValueError(f"vertex codes exceed {bits} bits (max {codes.max()})")
    out = []
    for j in range(1, bits + 1):
        s = sums.reshape(2**j, -1, 3).sum(axis=1)
        c = counts.reshape(2**j, -1).sum(axis=1)
        if np.any(c == 0):
            empty = np.flatnonzero(c == 0)
            raise ValueError(f"{empty.size} empty groups at prefix length {j} (first: {empty[0]})")
        out.append(s / c[:, None])
    return out


# --------------------------------------------------------------------------------------------
# The encoding of one object.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SurfaceEncoding:
    """The surface code of one object (what ``obj_XXXXXX.npz`` holds).

    Attributes:
      vertices: (N, 3) float32, mm, the upsampled mesh.
      faces: (F, 3) int32.
      vertex_codes: (N,) uint32, ``bits``-bit codes, first split = MSB.
      face_codes: (F,) uint32, by the face rule.
      centers: ``centers[j - 1]`` is ``centers_j``: (2**j, 3) float32 mm, the 3D point of each j-bit
        prefix.
      bits, seed, lloyd_iters: how it was made.
      vertex_colors: (N, 3) uint8 RGB or None.
      source: the mesh file; source_vertices, source_faces: its counts before upsampling;
      subdivisions: the number of midpoint-subdivision rounds; source_sha256: the file's hash.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_codes: np.ndarray
    face_codes: np.ndarray
    centers: tuple[np.ndarray, ...]
    bits: int
    seed: int
    lloyd_iters: int = 10
    vertex_colors: np.ndarray | None = None
    source: str = ""
    source_vertices: int = 0
    source_faces: int = 0
    subdivisions: int = 0
    source_sha256: str = ""  # of the mesh file's bytes ("" for built-in meshes / old files)

    @property
    def num_classes(self) -> int:
        return 2**self.bits

    def table(self, prefix_bits: int | None = None) -> np.ndarray:
        """The correspondence table for codes truncated to ``prefix_bits`` (default: all bits)."""
        j = self.bits if prefix_bits is None else prefix_bits
        if not 1 <= j <= self.bits:
            raise ValueError(f"prefix_bits must be in [1, {self.bits}], got {prefix_bits}")
        return self.centers[j - 1]

    def vertex_digits(self, radix: int) -> np.ndarray:
        """(N, bits / log2 radix) radix-``radix`` view of the vertex codes, MSB digit first."""
        return codes_lib.codes_to_digits(self.vertex_codes, self.bits, radix)

    def face_digits(self, radix: int) -> np.ndarray:
        """(F, bits / log2 radix) radix-``radix`` view of the face codes, MSB digit first."""
        return codes_lib.codes_to_digits(self.face_codes, self.bits, radix)

    def table_for_digits(self, radix: int, num_digits: int) -> np.ndarray:
        """Table indexed by the first ``num_digits`` radix-``radix`` digits read as one id."""
        return self.table(num_digits * codes_lib.digit_bits(radix))


def encode_mesh(
    mesh: meshes.Mesh, bits: int = DEFAULT_BITS, seed: int = 0, lloyd_iters: int = 10
) -> SurfaceEncoding:
    """Upsample ``mesh`` past 2**bits vertices and encode it."""
    bits = codes_lib.check_bits(bits)
    meshes.validate(mesh)
    up, rounds = meshes.upsample(mesh, 2**bits)
    levels = hierarchical_balanced_2means(up.vertices, bits, seed, lloyd_iters)
    vcodes = levels[-1]
    fcodes = face_codes_from_vertex_codes(up.faces, vcodes).astype(np.uint32)
    centers = tuple(c.astype(np.float32) for c in prefix_centers(up.vertices, vcodes, bits))
    return SurfaceEncoding(
        vertices=up.vertices.astype(np.float32),
        faces=up.faces.astype(np.int32),
        vertex_codes=vcodes.astype(np.uint32),
        face_codes=fcodes,
        centers=centers,
        bits=bits,
        seed=int(seed),
        lloyd_iters=int(lloyd_iters),
        vertex_colors=up.vertex_colors,
        source=mesh.source,
        source_vertices=mesh.num_vertices,
        source_faces=mesh.num_faces,
        subdivisions=rounds,
    )


def encode_file(
    path: str | os.PathLike, bits: int = DEFAULT_BITS, seed: int = 0, lloyd_iters: int = 10
) -> SurfaceEncoding:
    """Load a mesh file and encode it (see :func:`encode_mesh`)."""
    return encode_mesh(meshes.load_mesh(path), bits, seed, lloyd_iters)


# --------------------------------------------------------------------------------------------
# File format.
# --------------------------------------------------------------------------------------------

_REQUIRED = ("format_version", "vertices", "faces", "vertex_codes", "face_codes", "bits", "seed")


def save(encoding: SurfaceEncoding, path: str | os.PathLike) -> None:
    """Write ``encoding`` as a compressed ``.npz`` (no pickled objects), atomically.

    Keys (all plain arrays; strings are NumPy unicode scalars):
      format_version () int, bits () int, seed () int, lloyd_iters () int,
      vertices (N, 3) float32 mm, faces (F, 3) int32, vertex_codes (N,) uint32,
      face_codes (F,) uint32, centers_1 ... centers_<bits> ((2**j, 3) float32 mm),
      vertex_colors (N, 3) uint8 (only when the mesh has colours),
      source () str, source_vertices () int, source_faces () int, subdivisions () int,
      source_sha256 () str, created_unix () float.
    """
    path = os.fspath(path)
    arrays = {
        "format_version": np.int64(FORMAT_VERSION),
        "bits": np.int64(encoding.bits),
        "seed": np.int64(encoding.seed),
        "lloyd_iters": np.int64(encoding.lloyd_iters),
        "vertices": np.asarray(encoding.vertices, np.float32),
        "faces": np.asarray(encoding.faces, np.int32),
        "vertex_codes": np.asarray(encoding.vertex_codes, np.uint32),
        "face_codes": np.asarray(encoding.face_codes, np.uint32),
        "source": np.str_(encoding.source),
        "source_vertices": np.int64(encoding.source_vertices),
        "source_faces": np.int64(encoding.source_faces),
        "subdivisions": np.int64(encoding.subdivisions),
        "source_sha256": np.str_(encoding.source_sha256),
        "created_unix": np.float64(time.time()),
    }
    for j, c in enumerate(encoding.centers, start=1):
        arrays[f"centers_{j}"] = np.asarray(c, np.float32)
    if encoding.vertex_colors is not None:
        arrays["vertex_colors"] = np.asarray(encoding.vertex_colors, np.uint8)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    storage.write_bytes(path, buffer.getvalue())  # whole or not at all


def load(path: str | os.PathLike) -> SurfaceEncoding:
    """Read a surface-encoding ``.npz`` written by :func:`save`; errors name the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: surface encoding not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:
        raise ValueError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from e
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ValueError(f"{path}: not a zebrajax surface encoding, missing keys {missing}")
    version = int(data["format_version"])
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{path}: format_version {version}, this zebrajax reads {FORMAT_VERSION}; re-encode it"
        )
    bits = int(data["bits"])
    centers = []
    for j in range(1, bits + 1):
        key = f"centers_{j}"
        if key not in data or data[key].shape != (2**j, 3):
            got = data[key].shape if key in data else "missing"
            raise ValueError(f"{path}: {key} must have shape ({2**j}, 3), got {got}")
        centers.append(data[key])
    n, f = data["vertices"].shape[0], data["faces"].shape[0]
    if data["vertices"].shape != (n, 3) or data["faces"].shape != (f, 3):
        raise ValueError(f"{path}: bad vertices/faces shapes {data['vertices'].shape}, "
                         f"{data['faces'].shape}")
    if data["vertex_codes"].shape != (n,) or data["face_codes"].shape != (f,):
        raise ValueError(f"{path}: code arrays do not match {n} vertices and {f} faces")
    return SurfaceEncoding(
        vertices=data["vertices"],
        faces=data["faces"],
        vertex_codes=data["vertex_codes"],
        face_codes=data["face_codes"],
        centers=tuple(centers),
        bits=bits,
        seed=int(data["seed"]),
        lloyd_iters=int(data.get("lloyd_iters", 10)),
        vertex_colors=data.get("vertex_colors"),
        source=str(data.get("source", "")),
        source_vertices=int(data.get("source_vertices", 0)),
        source_faces=int(data.get("source_faces", 0)),
        subdivisions=int(data.get("subdivisions", 0)),
        source_sha256=str(data.get("source_sha256", "")),
    )

"""A built-in set of demo objects, generated in code (no downloaded assets).

Three textured, asymmetric shapes of LM-O-like size (80-200 mm), each a union of primitive parts
with its own base colour, centred on its bounding box as BOP models are.  Like the scanned BOP
objects they carry a texture: the base colour is modulated per vertex by three smooth waves of
the position (periods 45-70 mm, see :func:`_texture`), so the appearance varies across each face
instead of flat-coloured planes that only their silhouettes can place.  They feed the quick start
and the tests; :func:`write_models` writes them as a BOP ``models/`` folder.
"""

from __future__ import annotations

import os

import numpy as np

from zebrajax import storage
from zebrajax.surface import meshes

DEMO_NAMES = {1: "lblock", 2: "mug", 3: "drill"}


MAX_EDGE_MM = 6.0  # demo triangles are at most this long, so vertex density is near uniform


# Texture waves: (direction, period mm, phase) per RGB channel; fixed, so the objects are constant.
_WAVES = (((0.80, 0.35, 0.49), 70.0, 0.3), ((-0.30, 0.90, 0.31), 55.0, 1.9),
          ((0.20, -0.45, 0.87), 45.0, 4.1))


def _texture(v: np.ndarray, color) -> np.ndarray:
    """Per-vertex RGB: half the part's base colour plus three channel-wise smooth waves of the
    vertex position (a deterministic, aperiodic-looking 3D texture)."""
    base = np.asarray(color, np.float64)
    waves = []
    for direction, period, phase in _WAVES:
        d = np.asarray(direction) / np.linalg.norm(direction)
        waves.append(0.5 + 0.5 * np.sin(2 * np.pi * (v @ d) / period + phase))
    c = 0.5 * base + 127.0 * np.stack(waves, axis=1)
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


def _part(tm, color) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from trimesh import remesh

    v, f = remesh.subdivide_to_size(tm.vertices, tm.faces, max_edge=MAX_EDGE_MM, max_iter=20)
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    return v, f, _texture(v, color)


def _join(parts, source: str) -> meshes.Mesh:
    vs, fs, cs, offset = [], [], [], 0
    for v, f, c in parts:
        vs.append(v)
        fs.append(f + offset)
        cs.append(c)
        offset += v.shape[0]
    v = np.concatenate(vs)
    v -= 0.5 * (v.min(0) + v.max(0))  # BOP: origin at the bounding-box centre
    return meshes.validate(meshes.Mesh(v, np.concatenate(fs), np.concatenate(cs), source))


def _translated(tm, xyz):
    tm = tm.copy()
    tm.apply_translation(xyz)
    return tm


def _rotated(tm, angle, axis):
    import trimesh

    tm = tm.copy()
    tm.apply_transform(trimesh.transformations.rotation_matrix(angle, axis))
    return tm


def demo_mesh(obj_id: int) -> meshes.Mesh:
    """The demo object ``obj_id`` (1, 2 or 3) as a :class:`zebrajax.surface.meshes.Mesh` in mm."""
    import trimesh.creation as tc

    if obj_id == 1:  # an L-shaped block with a knob and a nose: no symmetry
        parts = [
            _part(_translated(tc.box((90, 35, 35)), (0, 0, 0)), (200, 60, 40)),
            _part(_translated(tc.box((35, 35, 70)), (-27.5, 0, 52.5)), (40, 160, 60)),
            _part(_translated(tc.icosphere(2, 14), (45, 0, 17.5)), (240, 220, 40)),
            _part(_translated(tc.cone(10, 30, sections=24), (30, 17.5, 5)), (50, 80, 220)),
        ]
    elif obj_id == 2:  # a mug: a cylinder with a side handle and an off-centre lid knob
        parts = [
            _part(tc.cylinder(40, 100, sections=48), (230, 230, 235)),
            _part(_translated(tc.box((30, 12, 60)), (52, 0, 5)), (180, 40, 40)),
            _part(_translated(tc.box((18, 12, 12)), (42, 0, 31)), (180, 40, 40)),
            _part(_translated(tc.icosphere(2, 9), (-18, 15, 53)), (30, 30, 30)),
        ]
    elif obj_id == 3:  # a drill: a body, a barrel and an inclined handle
        parts = [
            _part(tc.box((110, 45, 55)), (30, 90, 200)),
            _part(_translated(_rotated(tc.cylinder(9, 70, sections=24), np.pi / 2, (0, 1, 0)),
                              (85, 0, 8)), (90, 90, 90)),
            _part(_translated(_rotated(tc.box((35, 40, 95)), 0.35, (0, 1, 0)), (-30, 0, -70)),
                  (20, 20, 20)),
            _part(_translated(tc.box((30, 46, 14)), (-30, 0, -118)), (250, 140, 20)),
        ]
    else:
        raise ValueError(f"demo objects are {sorted(DEMO_NAMES)}, got obj_id {obj_id}")
    return meshes.merge_coincident(_join(parts, f"<demo obj {obj_id}: {DEMO_NAMES[obj_id]}>"))


def _diameter(vertices: np.ndarray) -> float:
    """Largest vertex-to-vertex distance (on convex-hull vertices, exact)."""
    from scipy.spatial import ConvexHull

    hull = vertices[ConvexHull(vertices).vertices]
    d2 = np.sum((hull[:, None] - hull[None]) ** 2, axis=-1)
    return float(np.sqrt(d2.max()))


def write_models(out_dir: str | os.PathLike, obj_ids=(1, 2, 3)) -> list[str]:
    """Write the demo objects as a BOP models folder (``obj_XXXXXX.ply`` + ``models_info.json``)."""
    import trimesh

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    info, paths = {}, []
    for obj_id in obj_ids:
        m = demo_mesh(obj_id)
        tm = trimesh.Trimesh(m.vertices, m.faces, vertex_colors=m.vertex_colors, process=False)
        path = os.path.join(out_dir, f"obj_{obj_id:06d}.ply")
        storage.write_bytes(path, trimesh.exchange.ply.export_ply(tm, encoding="binary"))
        paths.append(path)
        lo, hi = m.vertices.min(0), m.vertices.max(0)
        info[str(obj_id)] = {
            "diameter": round(_diameter(m.vertices), 4),
            "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2]),
        }
    storage.write_json(os.path.join(out_dir, "models_info.json"), info, indent=2)
    return paths

"""meshes: loading, validation errors, midpoint subdivision."""

import numpy as np
import pytest
import trimesh
import trimesh.creation

from zebrajax.surface import meshes


def _box():
    b = trimesh.creation.box((60.0, 40.0, 20.0))
    return meshes.Mesh(np.asarray(b.vertices, float), np.asarray(b.faces), None, "<box>")


def test_subdivision_counts_and_shape():
    m = _box()
    edges = {tuple(sorted(e)) for f in m.faces for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    s = meshes.subdivide_midpoint(m)
    assert s.num_vertices == m.num_vertices + len(edges)  # V' = V + E
    assert s.num_faces == 4 * m.num_faces
    # The shape is unchanged: same surface area, same volume, same bounding box, and every vertex
    # on the box surface (closed form: max_i |x_i| / half_i == 1).
    orig = trimesh.Trimesh(m.vertices, m.faces, process=False)
    new = trimesh.Trimesh(s.vertices, s.faces, process=False)
    assert new.area == pytest.approx(orig.area, rel=1e-12)
    assert new.volume == pytest.approx(orig.volume, rel=1e-12)
    half = np.array([30.0, 20.0, 10.0])
    np.testing.assert_allclose(np.max(np.abs(s.vertices) / half, axis=1), 1.0, atol=1e-12)
    assert new.is_watertight  # midpoints are shared between neighbouring faces


def test_subdivision_keeps_a_sphere_on_its_facets():
    ico = trimesh.creation.icosphere(1, radius=50.0)
    m = meshes.Mesh(np.asarray(ico.vertices), np.asarray(ico.faces), None, "<ico>")
    s = meshes.subdivide_midpoint(m)
    # Midpoints lie inside the sphere (on chords), never outside; old vertices are kept.
    r = np.linalg.norm(s.vertices, axis=1)
    assert r.max() <= 50.0 + 1e-9
    np.testing.assert_array_equal(s.vertices[: m.num_vertices], m.vertices)


def test_upsample_stops_at_the_first_count_above_the_threshold():
    m = _box()
    up, rounds = meshes.upsample(m, 1000)
    assert up.num_vertices > 1000
    prev = m
    for _ in range(rounds - 1):
        prev = meshes.subdivide_midpoint(prev)
    assert prev.num_vertices <= 1000


def test_colours_follow_subdivision():
    m = _box()
    m = meshes.Mesh(m.vertices, m.faces, np.full((m.num_vertices, 3), 200, np.uint8), "<box>")
    s = meshes.subdivide_midpoint(m)
    assert s.vertex_colors.shape == (s.num_vertices, 3) and np.all(s.vertex_colors == 200)


def test_load_real_lmo_model(lmo_root):
    m = meshes.load_mesh(lmo_root / "models" / "obj_000001.ply")
    # SOURCE.txt: obj_000001 has 5841 vertices in the file; merging coincident ones may drop some.
    assert 0 < m.num_vertices <= 5841 and m.num_faces > 0
    assert m.vertex_colors is not None and m.vertex_colors.shape == (m.num_vertices, 3)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"missing\.ply: mesh file not found"):
        meshes.load_mesh(tmp_path / "missing.ply")

    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"ply\nformat nonsense\n\x00\x01")
    with pytest.raises(ValueError, match="garbage.ply"):
        meshes.load_mesh(garbage)

    cloud = tmp_path / "cloud.ply"
    cloud.write_bytes(trimesh.PointCloud(np.random.rand(10, 3)).export(file_type="ply"))
    with pytest.raises(ValueError, match="cloud.ply"):
        meshes.load_mesh(cloud)

    flat = tmp_path / "flat.obj"  # every face has zero area: collinear vertices
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n")
    with pytest.raises(ValueError, match=r"flat\.obj: degenerate"):
        meshes.load_mesh(flat)


def test_validate_messages():
    v = np.zeros((4, 3))
    with pytest.raises(ValueError, match="empty mesh"):
        meshes.validate(meshes.Mesh(v, np.zeros((0, 3), int), None, "e.ply"))
    with pytest.raises(ValueError, match="triangles"):
        meshes.validate(meshes.Mesh(v, np.zeros((2, 4), int), None, "q.ply"))
    with pytest.raises(ValueError, match="out of range"):
        meshes.validate(meshes.Mesh(np.eye(3), np.array([[0, 1, 5]]), None, "o.ply"))
    bad = np.eye(3)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        meshes.validate(meshes.Mesh(bad, np.array([[0, 1, 2]]), None, "n.ply"))


def test_unreferenced_vertices_are_dropped_and_counted(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(40, 40, 40))
    stray = np.array([[987.0, 0, 0], [0, 900.0, 0]])  # e.g. points of a scanned table
    m = trimesh.Trimesh(np.concatenate([box.vertices, stray]), box.faces, process=False)
    m.export(tmp_path / "obj_000001.ply")
    got = meshes.load_mesh(tmp_path / "obj_000001.ply")
    assert got.dropped_vertices == 2 and got.num_vertices == 8
    assert np.abs(got.vertices).max() == 20.0  # the stray points are gone
    np.testing.assert_allclose(meshes.face_areas(got.vertices, got.faces).sum(), box.area)


def test_sizes_in_metres_or_unlike_models_info_are_errors(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(0.09, 0.06, 0.03))  # metres
    box.export(tmp_path / "m.ply")
    with pytest.raises(ValueError, match="m.ply.*metres"):
        meshes.check_size(meshes.load_mesh(tmp_path / "m.ply"))
    mm = meshes.load_mesh(tmp_path / "m.ply")
    mm = meshes.Mesh(mm.vertices * 1000, mm.faces, None, str(tmp_path / "mm.ply"))
    d = float(np.linalg.norm([90, 60, 30]))
    assert meshes.check_size(mm, d) == pytest.approx(d)  # the box's diagonal, exactly
    with pytest.raises(ValueError, match="models_info.json says"):
        meshes.check_size(mm, 1.2 * d)


def test_diameter_brute_force():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(400, 3)) * [50, 20, 10]
    brute = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).max())
    assert meshes.diameter(v) == pytest.approx(brute)

"""encoding: hierarchical balanced 2-means, face rule, prefix tables, the .npz format.

Every expectation is computed independently of the code under test: group sizes from floor/ceil
arithmetic, subsets with Python sets, means with a Python loop, face codes by hand.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zebrajax.surface import encoding
from zebrajax.surface import meshes


def _cloud(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)) * [50.0, 30.0, 10.0]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(bits=st.integers(1, 6), extra=st.integers(0, 300), seed=st.integers(0, 2**31 - 1),
       duplicates=st.booleans())
def test_every_level_is_balanced(bits, extra, seed, duplicates):
    n = 2**bits + extra  # odd and even counts, including exactly 2**bits
    pts = _cloud(n, seed)
    if duplicates:  # many coincident points: ties everywhere
        pts = np.round(pts / 40.0) * 40.0
    levels = encoding.hierarchical_balanced_2means(pts, bits, seed=seed % 1000)
    assert levels.shape == (bits, n)
    for i in range(bits):
        groups = 2 ** (i + 1)
        sizes = np.bincount(levels[i], minlength=groups)
        assert sizes.shape == (groups,)
        # Balanced halving keeps every group at floor or ceil of n / 2^(i+1).
        assert sizes.min() >= n // groups and sizes.max() <= -(-n // groups), (i, sizes)
        # Siblings differ by at most one.
        assert np.all(np.abs(sizes[0::2] - sizes[1::2]) <= 1)


def test_children_are_subsets_of_parents():
    pts = _cloud(700, 3)
    levels = encoding.hierarchical_balanced_2means(pts, 5, seed=1)
    for i in range(4):
        parent = {}
        for v, g in enumerate(levels[i]):
            parent.setdefault(int(g), set()).add(v)
        children = {}
        for v, g in enumerate(levels[i + 1]):
            children.setdefault(int(g), set()).add(v)
        for c, members in children.items():
            assert members <= parent[c // 2]
            assert members  # non-empty
        # The two children partition their parent.
        for p, members in parent.items():
            assert children[2 * p] | children[2 * p + 1] == members
            assert not children[2 * p] & children[2 * p + 1]


def test_deterministic_for_a_seed():
    pts = _cloud(1000, 7)
    a = encoding.hierarchical_balanced_2means(pts, 6, seed=5)
    b = encoding.hierarchical_balanced_2means(pts.copy(), 6, seed=5)
    np.testing.assert_array_equal(a, b)


def test_first_splits_separate_well_separated_blobs():
    rng = np.random.default_rng(0)
    centres = np.array([[-500.0, 0, 0], [500.0, 0, 0], [-500.0, 400, 0], [500.0, 400, 0]])
    blob = np.repeat(np.arange(4), 64)
    pts = centres[blob] + rng.normal(scale=5.0, size=(256, 3))
    levels = encoding.hierarchical_balanced_2means(pts, 4, seed=0)
    # Level 1 must cut along x (the widest gap), level 2 along y inside each half.
    side = levels[0]
    assert len(set(side[blob == 0]) | set(side[blob == 2])) == 1
    assert len(set(side[blob == 1]) | set(side[blob == 3])) == 1
    assert side[blob == 0][0] != side[blob == 1][0]
    quarter = levels[1]
    for b in range(4):
        assert len(set(quarter[blob == b])) == 1
    assert len(set(quarter.tolist())) == 4


def test_balancing_moves_the_cheapest_points():
    # 7 points: 5 near x = 0, 2 near x = 100.  Class sizes must be 3 and 4, so two of the
    # points near x = 0 must join the far class: the two with the largest x (cheapest to move).
    xs = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 100.0, 101.0])
    pts = np.stack([xs, np.zeros(7), np.zeros(7)], 1)
    lab = encoding.hierarchical_balanced_2means(pts, 1, seed=0)[0]
    far = lab[5]
    assert lab[6] == far
    assert sorted(np.flatnonzero(lab == far).tolist()) in ([3, 4, 5, 6], [4, 5, 6])
    assert np.bincount(lab).tolist() in ([3, 4], [4, 3])


def test_too_few_points_is_an_error():
    with pytest.raises(ValueError, match="upsample"):
        encoding.hierarchical_balanced_2means(_cloud(15), 4)


def test_face_rule_on_hand_made_triangles():
    vertex_codes = np.array([5, 5, 7, 9, 7], np.uint32)
    faces = np.array([
        [0, 1, 2],  # c0 == c1            -> 5
        [0, 2, 1],  # c0 == c2            -> 5
        [2, 0, 1],  # c1 == c2 only       -> 5 (c1)
        [2, 3, 4],  # c0 == c2            -> 7
        [3, 2, 4],  # c1 == c2 only       -> 7
        [3, 0, 2],  # all different       -> 9 (first vertex)
        [2, 4, 2],  # all equal           -> 7
    ])
    expected = [5, 5, 5, 7, 7, 9, 7]
    assert encoding.face_codes_from_vertex_codes(faces, vertex_codes).tolist() == expected


def test_prefix_tables_equal_brute_force_group_means():
    pts = _cloud(300, 11)
    bits = 5
    vcodes = encoding.hierarchical_balanced_2means(pts, bits, seed=2)[-1]
    tables = encoding.prefix_centers(pts, vcodes, bits)
    assert len(tables) == bits
    for j in range(1, bits + 1):
        assert tables[j - 1].shape == (2**j, 3)
        for k in range(2**j):
            members = [pts[v] for v in range(len(pts)) if int(vcodes[v]) >> (bits - j) == k]
            np.testing.assert_allclose(tables[j - 1][k], np.mean(members, axis=0), rtol=0, atol=1e-9)
    assert not np.isnan(np.concatenate(tables)).any()


def test_empty_group_is_an_error():
    with pytest.raises(ValueError, match="empty groups"):
        encoding.prefix_centers(np.zeros((3, 3)), np.array([0, 1, 3]), 2)


def _small_mesh():
    import trimesh.creation

    box = trimesh.creation.box((80.0, 40.0, 20.0))
    return meshes.Mesh(np.asarray(box.vertices), np.asarray(box.faces), None, "<box>")


def test_encode_mesh_end_to_end():
    enc = encoding.encode_mesh(_small_mesh(), bits=8, seed=0)
    n = enc.vertices.shape[0]
    assert n > 2**8 and enc.source_vertices == 8
    assert enc.vertex_codes.dtype == np.uint32 and enc.vertex_codes.max() < 2**8
    sizes = np.bincount(enc.vertex_codes, minlength=256)
    assert sizes.min() >= n // 256 and sizes.max() <= -(-n // 256)
    # Upsampling keeps the shape: the vertices stay on the box surface.
    half = np.array([40.0, 20.0, 10.0])
    np.testing.assert_allclose(np.max(np.abs(enc.vertices) / half, axis=1), 1.0, atol=1e-6)
    # Radix views of one code agree with each other.
    d4 = enc.vertex_digits(4)
    assert d4.shape == (n, 4)
    np.testing.assert_array_equal(d4[:, 0], enc.vertex_codes >> 6)
    np.testing.assert_array_equal(enc.table_for_digits(16, 1), enc.table(4))


def test_save_load_round_trip(tmp_path):
    enc = encoding.encode_mesh(_small_mesh(), bits=6, seed=3)
    path = tmp_path / "obj_000001.npz"
    encoding.save(enc, path)
    back = encoding.load(path)
    for field in ("vertices", "faces", "vertex_codes", "face_codes"):
        np.testing.assert_array_equal(getattr(back, field), getattr(enc, field))
    assert (back.bits, back.seed, back.source, back.subdivisions) == (6, 3, "<box>", enc.subdivisions)
    for a, b in zip(back.centers, enc.centers):
        np.testing.assert_array_equal(a, b)
    # Readable by plain NumPy without pickle, with the documented keys and dtypes.
    with np.load(path, allow_pickle=False) as z:
        assert int(z["format_version"]) == encoding.FORMAT_VERSION
        assert z["vertex_codes"].dtype == np.uint32 and z["faces"].dtype == np.int32
        assert z["centers_6"].shape == (64, 3) and z["centers_1"].shape == (2, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["obj_000001.npz"]  # no temporary left


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        encoding.load(tmp_path / "missing.npz")
    bad = tmp_path / "garbage.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="garbage.npz"):
        encoding.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, foo=np.zeros(3))
    with pytest.raises(ValueError, match="missing keys"):
        encoding.load(other)
    enc = encoding.encode_mesh(_small_mesh(), bits=3)
    path = tmp_path / "v.npz"
    encoding.save(enc, path)
    with np.load(path) as z:
        data = dict(z)
    data["format_version"] = np.int64(99)
    np.savez(path, **data)
    with pytest.raises(ValueError, match="format_version 99"):
        encoding.load(path)


def test_real_lmo_ape_at_full_size(lmo_root):
    enc = encoding.encode_file(lmo_root / "models" / "obj_000001.ply", bits=16, seed=0)
    n = enc.vertices.shape[0]
    assert n > 2**16
    sizes = np.bincount(enc.vertex_codes, minlength=2**16)
    assert sizes.min() >= n // 2**16 and sizes.max() <= -(-n // 2**16)
    # The leaf table lies on the object: inside its bounding box from models_info.
    import json

    info = json.loads((lmo_root / "models" / "models_info.json").read_text())["1"]
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]])
    hi = lo + np.array([info["size_x"], info["size_y"], info["size_z"]])
    assert np.all(enc.table() >= lo - 1e-3) and np.all(enc.table() <= hi + 1e-3)

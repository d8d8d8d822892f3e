"""Symmetry-aware labels: the canonical pose (closed form against brute force, invariance under
the symmetry group) and label images that are the same for every symmetric pose."""

import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from zebrajax.formats import bop, codemap
from zebrajax.rendering import labels
from zebrajax.surface import folder, symmetry


def _rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _info(disc=(), cont=()):
    return bop.ModelInfo(1, 100.0, np.zeros(3), np.ones(3), tuple(disc), tuple(cont))


def _flip(axis):
    m = np.eye(4)
    m[:3, :3] = symmetry.axis_rotation(axis, np.pi)
    return m


BOX_SYMS = [_flip([1, 0, 0]), _flip([0, 1, 0]), _flip([0, 0, 1])]  # a box's 180-degree turns


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([[0, 0, 1.0], [1.0, 0, 0], [0.3, -0.5, 0.8]]))
def test_best_angle_is_the_brute_force_optimum(seed, axis):
    R = _rot(np.random.default_rng(seed))
    grid = np.linspace(-np.pi, np.pi, 20001)
    errs = [np.linalg.norm(R @ symmetry.axis_rotation(axis, a) - np.eye(3)) for a in grid]
    theta = symmetry.best_angle(R, axis)
    best = np.linalg.norm(R @ symmetry.axis_rotation(axis, theta) - np.eye(3))
    assert best <= min(errs) + 1e-6


def test_official_z_formula():
    R = _rot(np.random.default_rng(3))
    assert symmetry.best_angle(R, [0, 0, 1]) == pytest.approx(
        np.arctan2(R[0, 1] - R[1, 0], R[0, 0] + R[1, 1]))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_canonical_pose_is_the_same_for_every_symmetric_pose(seed):
    rng = np.random.default_rng(seed)
    R, t = _rot(rng), rng.normal(size=3) * 100 + [0, 0, 800]
    # discrete: the box group {I, Rx, Ry, Rz}
    info = _info(BOX_SYMS)
    Rc, tc = symmetry.canonical_pose(R, t, info)
    for S in BOX_SYMS:
        R2, t2 = R @ S[:3, :3], R @ S[:3, 3] + t
        got = symmetry.canonical_pose(R2, t2, info)
        np.testing.assert_allclose(got[0], Rc, atol=1e-9)
        np.testing.assert_allclose(got[1], tc, atol=1e-9)
    # continuous about an offset axis: same image for every angle, same canonical pose
    offset = np.array([5.0, -3.0, 0.0])
    info = _info(cont=[{"axis": np.array([0, 0, 1.0]), "offset": offset}])
    Rc, tc = symmetry.canonical_pose(R, t, info)
    for phi in (0.3, 2.0, -1.1):
        rot = symmetry.axis_rotation([0, 0, 1], phi)
        R2, t2 = R @ rot, R @ (offset - rot @ offset) + t
        got = symmetry.canonical_pose(R2, t2, info)
        np.testing.assert_allclose(got[0], Rc, atol=1e-9)
        np.testing.assert_allclose(got[1], tc, atol=1e-9)


def test_asymmetric_objects_keep_their_pose():
    R, t = _rot(np.random.default_rng(0)), np.array([1.0, 2.0, 3.0])
    Rc, tc = symmetry.canonical_pose(R, t, _info())
    assert np.array_equal(Rc, R) and np.array_equal(tc, t)
    with pytest.raises(ValueError, match="continuous symmetries"):
        symmetry.canonical_pose(R, t, _info(cont=[{"axis": np.eye(3)[0], "offset": np.zeros(3)},
                                                 {"axis": np.eye(3)[1], "offset": np.zeros(3)}]))


def _box_dataset(root):
    """A BOP split with one box (symmetries_discrete: its three 180-degree turns), seen at a
    pose P in image 0 and at P composed with each symmetry in images 1-3."""
    models = root / "models"
    models.mkdir(parents=True)
    box = trimesh.creation.box(extents=(90, 60, 40))
    box.export(models / "obj_000001.ply")
    info = {"1": {"diameter": float(np.linalg.norm([90, 60, 40])), "min_x": -45, "min_y": -30,
                  "min_z": -20, "size_x": 90, "size_y": 60, "size_z": 40,
                  "symmetries_discrete": [S.reshape(-1).tolist() for S in BOX_SYMS]}}
    (models / "models_info.json").write_text(json.dumps(info))
    (root / "camera.json").write_text(json.dumps({"width": 160, "height": 120, "fx": 200.0,
                                                  "fy": 200.0, "cx": 80.0, "cy": 60.0}))
    scene = root / "test" / "000000"
    scene.mkdir(parents=True)
    R = _rot(np.random.default_rng(7))
    t = np.array([5.0, -4.0, 400.0])
    gts, cams = {}, {}
    for k, S in enumerate([np.eye(4)] + BOX_SYMS):
        Rk, tk = R @ S[:3, :3], R @ S[:3, 3] + t
        gts[str(k)] = [{"cam_R_m2c": Rk.reshape(-1).tolist(), "cam_t_m2c": tk.tolist(), "obj_id": 1}]
        cams[str(k)] = {"cam_K": [200.0, 0, 80.0, 0, 200.0, 60.0, 0, 0, 1], "depth_scale": 1.0}
    (scene / "scene_gt.json").write_text(json.dumps(gts))
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    folder.encode_folder(folder.find_models(str(models)), str(root / "codes"), bits=6,
                         progress=False)
    return root


def test_symmetric_poses_give_the_same_label_image(tmp_path):
    root = _box_dataset(tmp_path)
    maps = {}
    for aware in (False, True):
        out = tmp_path / f"labels_{aware}"
        labels.run(str(root), "test", str(root / "codes"), str(out), progress=False,
                   symmetry_aware=aware)
        maps[aware] = [codemap.read_code_map(out / "000000" / f"{k:06d}_000000.png")
                       for k in range(4)]
    masks = [m >= 0 for m in maps[False]]
    # one silhouette (a symmetric object), up to rasterisation at the edges
    assert all((masks[0] != m).sum() <= 0.01 * masks[0].sum() for m in masks)
    assert masks[0].sum() > 500
    assert not all(np.array_equal(maps[False][0], m) for m in maps[False][1:])  # plain: differ
    for m in maps[True][1:]:
        np.testing.assert_array_equal(m, maps[True][0])  # symmetry-aware: one label image
    with pytest.raises(ValueError, match="symmetry_aware"):  # never mixed in one folder
        labels.run(str(root), "test", str(root / "codes"), str(tmp_path / "labels_True"),
                   progress=False, symmetry_aware=False)

"""bop: readers on the real LM-O subset, symmetry sets against closed forms, error messages."""

import json
import math

import cv2
import numpy as np
import pytest

from zebrajax.formats import bop


def test_real_lmo_models_info(lmo_root):
    info = bop.load_models_info(lmo_root / "models" / "models_info.json")
    assert sorted(info) == list(bop.DATASETS["lmo"].obj_ids)
    assert info[1].diameter == pytest.approx(102.099)
    assert info[8].diameter == pytest.approx(261.472)
    # Only eggbox (10) and glue (11) carry symmetries, one discrete each.
    assert {k for k, v in info.items() if v.is_symmetric} == {10, 11}
    syms = bop.symmetry_transforms(info[10])
    assert len(syms) == 2
    np.testing.assert_array_equal(syms[0]["R"], np.eye(3))
    R = syms[1]["R"]
    assert syms[1]["t"].shape == (3, 1)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)  # a rotation (file has 6 digits)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-4)
    assert syms[1]["t"][1, 0] == pytest.approx(0.694388)


def test_real_lmo_scene(lmo_root):
    scene = lmo_root / "test" / "000002"
    cams = bop.load_scene_camera(scene / "scene_camera.json")
    gts = bop.load_scene_gt(scene / "scene_gt.json")
    infos = bop.load_scene_gt_info(scene / "scene_gt_info.json")
    ids = [3, 72, 156, 263, 368, 476, 571, 750, 801, 903]
    assert sorted(cams) == sorted(gts) == sorted(infos) == ids
    K = cams[3].K
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                               [572.4114, 573.57043, 325.2611, 242.04899])
    assert cams[3].depth_scale == 1.0
    for im_id in ids:
        assert len(gts[im_id]) == len(infos[im_id])
        assert {g.obj_id for g in gts[im_id]} == set(bop.DATASETS["lmo"].obj_ids)
        for g, i in zip(gts[im_id], infos[im_id]):
            # Real LM-O GT "rotations" carry up to 0.5 % scale (images 750, 801, 903): they are
            # kept as stored, but must be near-rotations.
            sv = np.linalg.svd(g.R, compute_uv=False)
            assert np.all(np.abs(sv - 1) < 0.01) and np.linalg.det(g.R) > 0
            assert 300 < g.t[2] < 1600  # mm, the LM-O depth range
            assert 0 <= i.visib_fract <= 1
            if i.px_count_all:
                assert i.visib_fract == pytest.approx(i.px_count_visib / i.px_count_all, abs=1e-3)
    targets = bop.load_test_targets(lmo_root / "test_targets_bop19.json")
    assert len(targets) == 77
    assert {t.im_id for t in targets} == set(ids)
    img = bop.load_image(bop.image_path(str(scene), 3))
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    raw = cv2.imread(str(scene / "rgb" / "000003.png"))
    np.testing.assert_array_equal(img, raw[:, :, ::-1])  # RGB order
    cam = bop.load_camera(lmo_root / "camera.json")
    assert (cam["width"], cam["height"]) == (640, 480)


def test_real_gt_projects_into_its_box(lmo_root):
    """The GT pose and K put the model's projected centre inside bbox_obj (all in-image objects)."""
    scene = lmo_root / "test" / "000002"
    cams = bop.load_scene_camera(scene / "scene_camera.json")
    gts = bop.load_scene_gt(scene / "scene_gt.json")
    infos = bop.load_scene_gt_info(scene / "scene_gt_info.json")
    for im_id, insts in gts.items():
        for g, i in zip(insts, infos[im_id]):
            p = cams[im_id].K @ g.t
            u, v = p[:2] / p[2]
            x, y, w, h = i.bbox_obj
            assert x <= u <= x + w and y <= v <= y + h


def test_continuous_symmetry_closed_form():
    info = bop.ModelInfo(1, 100.0, np.zeros(3), np.ones(3), (),
                         ({"axis": np.array([0.0, 0.0, 2.0]), "offset": np.array([10.0, -5.0, 3.0])},))
    syms = bop.symmetry_transforms(info, 0.01)
    n = math.ceil(math.pi / 0.01)
    assert n == 315 and len(syms) == n
    for k, s in enumerate(syms):
        a = 2 * math.pi * k / n
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        np.testing.assert_allclose(s["R"], Rz, atol=1e-12)
        # Points on the axis through the offset are fixed.
        p = np.array([[10.0], [-5.0], [42.0]])
        np.testing.assert_allclose(s["R"] @ p + s["t"], p, atol=1e-9)


def test_discrete_and_continuous_combine():
    flip = np.eye(4)
    flip[:3, :3] = np.diag([1.0, -1.0, -1.0])  # 180 deg about x
    info = bop.ModelInfo(1, 100.0, np.zeros(3), np.ones(3), (flip,),
                         ({"axis": np.array([0.0, 0.0, 1.0]), "offset": np.zeros(3)},))
    syms = bop.symmetry_transforms(info, 0.1)
    n = math.ceil(math.pi / 0.1)
    assert len(syms) == 2 * n
    # Second half: R_c(k) @ flip.
    a = 2 * math.pi / n
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(syms[n + 1]["R"], Rz @ flip[:3, :3], atol=1e-12)
    mats = bop.symmetry_matrices(info, 0.1)
    assert mats.shape == (2 * n, 4, 4)


def test_dataset_table():
    ycbv = bop.dataset_info("ycbv")
    assert ycbv.is_symmetric(13) and not ycbv.is_symmetric(18)
    assert ycbv.is_symmetric(18, "bop")
    assert ycbv.name_of(2) == "003_cracker_box"
    assert bop.dataset_info("tless").test_split == "test_primesense"
    assert bop.dataset_info("itodd").image_modality == "gray"
    for name in ("lmo", "ycbv", "tless", "tudl", "icbin", "itodd", "hb"):
        d = bop.dataset_info(name)
        assert set(d.symmetric_obj_ids) <= set(d.obj_ids)
    with pytest.raises(ValueError, match="unknown BOP dataset 'xyz'"):
        bop.dataset_info("xyz")


def test_masks_and_depth(tmp_path):
    m = np.zeros((4, 5), np.uint8)
    m[1:3, 2:4] = 255
    cv2.imwrite(str(tmp_path / "m.png"), m)
    np.testing.assert_array_equal(bop.load_mask(tmp_path / "m.png"), m > 0)
    d = np.array([[0, 1000], [2500, 65535]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), d)
    np.testing.assert_allclose(bop.load_depth(tmp_path / "d.png", 0.1), d * 0.1, rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="nothere.png"):
        bop.load_mask(tmp_path / "nothere.png")
    (tmp_path / "bad.png").write_bytes(b"no image")
    with pytest.raises(ValueError, match="bad.png"):
        bop.load_mask(tmp_path / "bad.png")


def test_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="scene_gt.json"):
        bop.load_scene_gt(tmp_path / "scene_gt.json")
    p = tmp_path / "scene_camera.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="scene_camera.json: malformed JSON"):
        bop.load_scene_camera(p)
    p.write_text(json.dumps({"0": {"cam_K": [1, 2, 3]}}))
    with pytest.raises(ValueError, match="image 0 cam_K must have 9 numbers"):
        bop.load_scene_camera(p)
    g = tmp_path / "scene_gt.json"
    g.write_text(json.dumps({"5": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}]}))
    with pytest.raises(ValueError, match="image 5 gt 0 has no field 'cam_t_m2c'"):
        bop.load_scene_gt(g)
    mi = tmp_path / "models_info.json"
    mi.write_text(json.dumps({"1": {"diameter": 10}}))
    with pytest.raises(ValueError, match="object 1 has no field 'min_x'"):
        bop.load_models_info(mi)
    with pytest.raises(FileNotFoundError, match="rgb"):
        bop.image_path(str(tmp_path), 3)

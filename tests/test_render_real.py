"""Rendering against the real LM-O test annotations (BOP's scene_gt_info of scene 2)."""

import numpy as np
import pytest

from zebrajax.formats import bop
from zebrajax.rendering import annotate
from zebrajax.surface import meshes


@pytest.fixture(scope="module")
def lmo_annotations(lmo_root):
    scene = lmo_root / "test" / "000002"
    cams = bop.load_scene_camera(scene / "scene_camera.json")
    gts = bop.load_scene_gt(scene / "scene_gt.json")
    infos = bop.load_scene_gt_info(scene / "scene_gt_info.json")
    ann = annotate.SceneAnnotator(640, 480)  # default pixel_center="bop"
    for obj_id in bop.DATASETS["lmo"].obj_ids:
        m = meshes.load_mesh(bop.model_path(lmo_root / "models", obj_id))
        ann.add(obj_id, m.vertices, m.faces)
    out = {}
    for im_id, insts in gts.items():
        res = ann.annotate([g.obj_id for g in insts], [g.R for g in insts], [g.t for g in insts],
                           cams[im_id].K)
        out[im_id] = (insts, infos[im_id], res)
    ann.close()
    return out


@pytest.mark.slow
def test_silhouettes_match_bop_gt_info(lmo_annotations):
    exact = total = 0
    for im_id, (insts, infos, res) in lmo_annotations.items():
        for info, r in zip(infos, res):
            x, y, w, h = info.bbox_obj
            if not (x >= 0 and y >= 0 and x + w < 640 and y + h < 480):
                continue
            total += 1
            diff = np.abs(np.array(r["gt_info"]["bbox_obj"]) - info.bbox_obj).max()
            assert diff <= 1, (im_id, r["gt_info"]["bbox_obj"], info.bbox_obj)
            exact += diff == 0
            assert r["gt_info"]["px_count_all"] == pytest.approx(info.px_count_all, rel=0.01)
    assert total >= 60
    assert exact >= 0.95 * total, f"{exact}/{total} boxes exact"


def test_visible_counts_and_partition(lmo_annotations):
    for im_id, (insts, infos, res) in lmo_annotations.items():
        for info, r in zip(infos, res):
            # BOP counted pixels without sensor depth as visible and saw unannotated occluders.
            need = info.px_count_visib - (info.px_count_all - info.px_count_valid)
            assert r["gt_info"]["px_count_visib"] >= 0.95 * need, (im_id, info)
            assert not (r["mask_visib"] & ~r["mask"]).any()
        vis = np.stack([r["mask_visib"] for r in res])
        full = np.stack([r["mask"] for r in res])
        assert vis.sum(0).max() <= 1
        np.testing.assert_array_equal(vis.any(0), full.any(0))

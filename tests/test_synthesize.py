"""synthesize: a BOP split whose scene_gt_info agrees with its own masks; determinism; resume."""

import hashlib
import json

import cv2
import numpy as np
import pytest

from zebrajax import synthesize
from zebrajax.formats import bop
from zebrajax.rendering import annotate
from zebrajax.rendering import photo, scenes, synthesis

CFG = synthesis.SynthConfig.from_defaults(width=320, height=240,
                             K=(300.0, 0.0, 160.0, 0.0, 300.0, 120.0, 0.0, 0.0, 1.0),
                             min_objects=3, max_objects=5, images_per_scene=3,
                             demo=True)


def _digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "synthesis.json":
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    synthesis.synthesize(CFG, str(out), 5, seed=3, progress=False)
    return out


def test_writes_a_complete_bop_split(synth):
    assert bop.list_scenes(synth, "train_pbr") == [0, 1]
    info = bop.load_models_info(synth / "models" / "models_info.json")
    assert sorted(info) == [1, 2, 3]
    cam = bop.load_camera(synth / "camera.json")
    assert (cam["width"], cam["height"]) == (320, 240)
    n_images = 0
    for scene_id in (0, 1):
        scene = synth / "train_pbr" / f"{scene_id:06d}"
        gts = bop.load_scene_gt(scene / "scene_gt.json")
        cams = bop.load_scene_camera(scene / "scene_camera.json")
        infos = bop.load_scene_gt_info(scene / "scene_gt_info.json")
        assert sorted(gts) == sorted(cams) == sorted(infos)
        for im_id, insts in gts.items():
            n_images += 1
            assert 3 <= len(insts) <= 5 and len(infos[im_id]) == len(insts)
            img = bop.load_image(bop.image_path(str(scene), im_id))
            assert img.shape == (240, 320, 3)
            depth = bop.load_depth(scene / "depth" / f"{im_id:06d}.png", cams[im_id].depth_scale)
            visib = []
            for gt_id, (g, i) in enumerate(zip(insts, infos[im_id])):
                m = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, False))
                mv = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, True))
                visib.append(mv)
                assert not (mv & ~m).any()  # visible never exceeds full
                assert i.px_count_visib == mv.sum()
                assert i.px_count_valid == m.sum()
                assert i.px_count_all >= m.sum()  # also counts the part outside the image
                assert i.visib_fract == pytest.approx(mv.sum() / max(i.px_count_all, 1))
                if mv.any():
                    assert list(i.bbox_visib) == annotate.bbox_from_mask(mv)
                    if i.px_count_all == m.sum():  # fully inside: bbox_obj is the mask's box
                        assert list(i.bbox_obj) == annotate.bbox_from_mask(m)
                    else:  # truncated: the box reaches outside the image
                        x, y, w, h = i.bbox_obj
                        assert x < 0 or y < 0 or x + w >= 320 or y + h >= 240
                # The depth image is the scene depth: the visible object's surface.
                if mv.sum() > 50:
                    inner = cv2.erode(mv.astype(np.uint8), np.ones((3, 3))) > 0
                    z = depth[inner]
                    assert np.all(z > 0) and abs(np.median(z) - g.t[2]) < 0.6 * info[g.obj_id].diameter
            v = np.stack(visib)
            assert v.sum(0).max() <= 1
            np.testing.assert_array_equal(v.any(0), depth > 0)  # same pixel convention as rgb
    assert n_images == 5
    record = json.loads((synth / "train_pbr" / "synthesis.json").read_text())
    assert record["seed"] == 3 and record["pixel_center"] == "opencv"


def test_visible_masks_agree_with_an_independent_render(synth):
    """Each mask against a second computation: the object rendered alone by the colour renderer
    (another GL path than the annotator), visible where its own depth is the scene's depth image
    (to the PNG's 0.1 mm quantum); px_count_visib against that count."""
    from zebrajax.rendering import renderer
    from zebrajax.surface import meshes

    infos_m = bop.load_models_info(synth / "models" / "models_info.json")
    checked = 0
    with renderer.Renderer(320, 240) as r:
        for o in infos_m:
            m = meshes.load_mesh(bop.model_path(synth / "models", o))
            r.add_color_model(o, m.vertices, m.faces)
        for scene_id in (0, 1):
            scene = synth / "train_pbr" / f"{scene_id:06d}"
            gts = bop.load_scene_gt(scene / "scene_gt.json")
            cams = bop.load_scene_camera(scene / "scene_camera.json")
            infos = bop.load_scene_gt_info(scene / "scene_gt_info.json")
            for im_id, insts in gts.items():
                depth = bop.load_depth(scene / "depth" / f"{im_id:06d}.png",
                                       cams[im_id].depth_scale)
                for gt_id, g in enumerate(insts):
                    _, own = r.render_rgb([g.obj_id], [renderer.pose_matrix(g.R, g.t)],
                                          cams[im_id].K)
                    expected = (own > 0) & (own <= depth + cams[im_id].depth_scale)
                    m = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, False))
                    mv = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, True))
                    n = infos[im_id][gt_id].px_count_visib
                    # (two surfaces within a depth quantum may fall either way: 2 px of slack)
                    assert (m ^ (own > 0)).sum() <= 2
                    assert (mv ^ expected).sum() <= 2 and abs(n - int(expected.sum())) <= 2
                    checked += n > 0
    assert checked >= 10


def test_scenes_have_occlusions(synth):
    fracs = [i.visib_fract for s in (0, 1) for insts in bop.load_scene_gt_info(
        synth / "train_pbr" / f"{s:06d}" / "scene_gt_info.json").values() for i in insts]
    assert min(fracs) < 0.95  # some object is occluded or truncated
    assert max(fracs) > 0.5


@pytest.mark.slow
def test_deterministic_and_resumable(synth, tmp_path):
    a = tmp_path / "a"
    synthesis.synthesize(CFG, str(a), 3, seed=3, progress=False)
    first = (a / "train_pbr" / "000000" / "rgb" / "000000.jpg").stat().st_mtime_ns
    stats = synthesis.synthesize(CFG, str(a), 5, seed=3, progress=False)
    assert stats["skipped"] == 3
    assert (a / "train_pbr" / "000000" / "rgb" / "000000.jpg").stat().st_mtime_ns == first
    assert _digest(a) == _digest(synth)  # 3 + 2 resumed == 5 at once, byte for byte
    b = tmp_path / "b"
    synthesis.synthesize(CFG, str(b), 2, seed=4, progress=False)
    assert (b / "train_pbr/000000/rgb/000000.jpg").read_bytes() != (
        synth / "train_pbr/000000/rgb/000000.jpg").read_bytes()


def test_poses_cover_the_view_sphere():
    rng = np.random.default_rng(0)
    zs = np.array([scenes.random_rotation(rng)[2] for _ in range(4000)])  # camera axis in model
    # Uniform rotations: the viewing direction is uniform on the sphere, so each coordinate of it is
    # uniform on [-1, 1] (Archimedes): mean 0, variance 1/3.
    assert abs(zs.mean()) < 0.03 and zs.var(axis=0) == pytest.approx(np.full(3, 1 / 3), abs=0.03)
    R = scenes.random_rotation(rng)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_cli_errors(tmp_path, capsys):
    assert synthesize.main(["--models", str(tmp_path / "none"), "--out", str(tmp_path / "o"),
                            "--images", "1"]) == 2
    assert "models folder not found" in capsys.readouterr().err


def test_resume_with_other_settings_is_an_error(tmp_path):
    synthesis.synthesize(CFG, str(tmp_path), 1, seed=3, progress=False)
    import dataclasses

    other = dataclasses.replace(CFG, views="upper")
    with pytest.raises(ValueError, match="other settings"):
        synthesis.synthesize(other, str(tmp_path), 2, seed=3, progress=False)


def test_backgrounds_never_depend_on_what_is_installed(monkeypatch, tmp_path):
    import sys


    assert photo.natural_images("") == []  # procedural only, whether or not scikit-image is here
    monkeypatch.setitem(sys.modules, "skimage", None)  # as on a machine without it
    assert photo.natural_images("") == []
    with pytest.raises(ImportError, match="scikit-image"):
        photo.natural_images("skimage")
    with pytest.raises(FileNotFoundError, match="not found"):
        photo.natural_images(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="no readable images"):
        photo.natural_images(str(tmp_path))


def test_a_finished_split_starts_no_renderer_and_rewrites_nothing(synth, tmp_path, monkeypatch):
    """Every training start calls synthesize on its splits: a finished one returns at once (no
    renderer made, about 0.7 s each before) and leaves its records as they were."""
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(synth, out)
    records = sorted((out / "train_pbr").rglob("scene_*.json"))
    stamps = [p.stat().st_mtime_ns for p in records]

    def no_renderer(*args):
        raise AssertionError("a renderer was started for a finished split")

    monkeypatch.setattr(synthesis, "_init_worker", no_renderer)
    stats = synthesis.synthesize(CFG, str(out), 5, seed=3, progress=False)
    assert stats == {"images": 5, "skipped": 5}
    assert [p.stat().st_mtime_ns for p in records] == stamps
    with pytest.raises(AssertionError, match="renderer was started"):  # (one image more: it is)
        synthesis.synthesize(CFG, str(out), 6, seed=3, progress=False)


def test_the_recorded_photo_count_is_that_of_the_loaded_photos(tmp_path):
    """synthesis.json's natural_backgrounds (photo.natural_count, no pixels kept) equals the
    number of photos natural_images loads: an unreadable file in a folder is left out of both,
    a large photo is counted once (it is only scaled)."""
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.full((40, 60, 3), 90, np.uint8))
    cv2.imwrite(str(folder / "b.jpg"), np.full((1200, 900, 3), 30, np.uint8))
    (folder / "c.jpg").write_bytes(b"not a jpeg")
    assert photo.natural_count(str(folder)) == len(photo.natural_images(str(folder))) == 2
    assert photo.natural_count("") == len(photo.natural_images("")) == 0
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.png").write_bytes(b"not a png")
    for f in (photo.natural_count, photo.natural_images):
        with pytest.raises(ValueError, match=f"no readable images: {bad}"):
            f(str(bad))


@pytest.mark.slow
@pytest.mark.parametrize("source", ["skimage", "ufoai"])
def test_the_recorded_count_of_the_named_sources(source):
    """For the named sources natural_count takes the listing's length; every listed photo loads."""
    from zebrajax.formats import photos

    try:
        n = photo.natural_count(source)
    except (ImportError, FileNotFoundError) as e:
        pytest.skip(f"{source} photos not installed here: {e}")
    assert n == len(photo.natural_images(source)) == len(photos.photo_source(source)) > 0

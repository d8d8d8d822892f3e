"""Table-top scenes, camera effects and occlusion by props: closed forms and invariants."""

import dataclasses

import numpy as np
import pytest

from zebrajax.formats import bop
from zebrajax.rendering import annotate, photo, renderer, scenes, synthesis
from zebrajax.surface import demo

TABLE = synthesis.SynthConfig.from_defaults(
    width=320, height=240, demo=True, views="table", min_objects=3, max_objects=3,
    distractors=4, occluders=2, random_materials=True, camera_effects=True, images_per_scene=4)


def _shapes():
    return {o: scenes.Shape.of(demo.demo_mesh(o).vertices) for o in (1, 2, 3)}


def test_look_at_closed_form():
    eye, target = np.array([300.0, -400.0, 500.0]), np.array([10.0, 20.0, 0.0])
    R, t = scenes.look_at(eye, target)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ eye + t, 0, atol=1e-9)  # the camera centre
    p = R @ target + t  # on the optical axis, at the distance
    np.testing.assert_allclose(p[:2], 0, atol=1e-9)
    assert p[2] == pytest.approx(np.linalg.norm(eye - target))
    above = R @ (target + [0, 0, 100.0]) + t
    assert above[1] < 0  # world up is image up (OpenCV y points down)


@pytest.mark.parametrize("seed", range(6))
def test_table_scene_objects_rest_on_the_table_apart(seed):
    shapes = _shapes()
    cfg = dataclasses.replace(TABLE, max_objects=6)
    s = scenes.sample_table_scene(np.random.default_rng(seed), [1, 2, 3], shapes, cfg)
    T_cw = s.props[0].pose  # the table's pose is the world -> camera transform
    R_cw, t_cw = T_cw[:3, :3], T_cw[:3, 3]
    eye = -R_cw.T @ t_cw
    # The camera: distance and elevation within the configured ranges (the optical axis meets
    # the table at the point looked at).
    axis = R_cw[2]
    el = np.degrees(np.arcsin(-axis[2]))
    assert cfg.elevation[0] - 1e-6 <= el <= cfg.elevation[1] + 1e-6
    hit = eye + axis * (-eye[2] / axis[2])
    assert cfg.distance[0] - 1e-6 <= np.linalg.norm(eye - hit) <= cfg.distance[1] + 1e-6
    footprints = []
    for obj_id, R, t in s.instances:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        world = (shapes[obj_id].points @ R.T + t - t_cw) @ R_cw  # camera -> world
        assert world[:, 2].min() == pytest.approx(0.0, abs=1e-6)  # resting on z = 0
        R_w = R_cw.T @ R
        tilt = np.degrees(np.arccos(np.clip(R_w[2, 2], -1, 1)))  # model z against world z
        assert tilt <= cfg.tilt + 1e-6
        centre = R_cw.T @ (t - t_cw)
        footprints.append((centre[:2], 0.85 * shapes[obj_id].radius))
    for i, (a, ra) in enumerate(footprints):
        for b, rb in footprints[:i]:
            assert np.hypot(*(a - b)) >= ra + rb - 1e-6
    assert 1 + 0 <= len(s.props) <= 1 + cfg.distractors + cfg.occluders
    assert all(kind in ("point_at", "directional") for kind, *_ in s.lights)


def test_table_scene_is_a_pure_function_of_the_seed():
    a = scenes.sample_table_scene(np.random.default_rng(5), [1, 2, 3], _shapes(), TABLE)
    b = scenes.sample_table_scene(np.random.default_rng(5), [1, 2, 3], _shapes(), TABLE)
    for (oa, Ra, ta), (ob, Rb, tb) in zip(a.instances, b.instances):
        assert oa == ob and np.array_equal(Ra, Rb) and np.array_equal(ta, tb)
    assert len(a.props) == len(b.props)
    assert all(np.array_equal(p.vertex_colors, q.vertex_colors) for p, q in
               zip(a.props[1:], b.props[1:]))


def test_kelvin_rgb():
    np.testing.assert_allclose(photo.kelvin_rgb(6600), 1.0, atol=0.02)  # white
    warm, cool = photo.kelvin_rgb(2700), photo.kelvin_rgb(10000)
    assert warm[0] == 1.0 and warm[0] > warm[1] > warm[2]
    assert cool[2] == 1.0 and cool[2] > cool[0]


def test_camera_effects_are_seeded_and_change_the_image():
    img = np.random.default_rng(0).integers(0, 256, (60, 80, 3)).astype(np.uint8)
    a = photo.camera_effects(np.random.default_rng(1), img)
    b = photo.camera_effects(np.random.default_rng(1), img)
    assert a.shape == img.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a, img)


def _blob(shift=(0.0, 0.0)):
    """A Gaussian spot (sigma 4 px) on grey, its centre at (40.3, 30.6) + shift (x, y)."""
    yy, xx = np.mgrid[0:64, 0:80].astype(np.float64)
    cx, cy = 40.3 + shift[0], 30.6 + shift[1]
    return 60.0 + 150.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 4.0 ** 2))


def _centroid(img):
    """Intensity-weighted centroid (x, y) of what lies above the median (the background)."""
    v = img.astype(np.float64).mean(-1) if img.ndim == 3 else img.astype(np.float64)
    w = np.clip(v - np.median(v) - 0.2 * (v.max() - np.median(v)), 0, None)
    yy, xx = np.mgrid[0:v.shape[0], 0:v.shape[1]]
    return np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()


@pytest.mark.parametrize("k", photo.MOTION_BLUR_SIZES)
def test_motion_blur_keeps_the_centroid(k):
    """Convolution moves an image's centroid by its kernel's centroid offset from the anchor: 0
    for the centred odd kernels at every angle (closed form: the blurred spot's centroid)."""
    img = _blob().astype(np.float32)
    c0 = _centroid(img - 60.0)
    for angle in range(0, 180, 15):
        out = photo.motion_blur(img - 60.0, k, float(angle))
        yy, xx = np.mgrid[0:64, 0:80]
        w0, w1 = img - 60.0, out
        m0 = np.array([(w0 * xx).sum(), (w0 * yy).sum()]) / w0.sum()
        m1 = np.array([(w1 * xx).sum(), (w1 * yy).sum()]) / w1.sum()
        np.testing.assert_allclose(m1, m0, atol=1e-3)  # the first moment, exactly
        assert np.abs(_centroid(out) - c0).max() < 0.05
    with pytest.raises(ValueError, match="odd"):
        photo.motion_blur(img, 4, 0.0)


def test_camera_effects_keep_geometry():
    """Every camera effect (gains, exposure, gamma, defocus, motion blur, noise, JPEG) over 60
    seeds leaves a spot where it was: centroid within 0.15 px (an even blur kernel moves it
    0.5-0.86 px), while a spot shifted by 0.5 px is told apart."""
    img = np.repeat(_blob()[..., None], 3, 2).astype(np.uint8)
    c0 = _centroid(img)
    assert np.abs(_centroid(np.repeat(_blob((0.5, 0.0))[..., None], 3, 2).astype(np.uint8))
                  - c0)[0] > 0.4
    shifts = [np.abs(_centroid(photo.camera_effects(np.random.default_rng(s), img)) - c0).max()
              for s in range(60)]
    assert max(shifts) < 0.15, max(shifts)


def test_props_occlude_the_objects_they_cover():
    """The visible mask with a prop in front equals the object's own mask minus the pixels where
    the prop, rendered alone, is nearer (an independent pair of renders)."""
    m = demo.demo_mesh(1)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    box = scenes._primitive(np.random.default_rng(0), 80.0, 40.0)
    prop = renderer.Prop(np.asarray(box.vertices), np.asarray(box.faces),
                         renderer.pose_matrix(np.eye(3), [10.0, 0.0, 300.0]))
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    with renderer.Renderer(320, 240) as r:
        r.add_color_model(1, m.vertices, m.faces)
        _, scene_depth = r.render_rgb([1], [renderer.pose_matrix(R, t)], K, props=(prop,))
        _, prop_depth = r.render_rgb([], [], K, props=(prop,))
    ann = annotate.SceneAnnotator(320, 240, pixel_center="opencv")
    ann.add(1, m.vertices, m.faces)
    a = ann.annotate([1], [R], [t], K, scene_depth=scene_depth)[0]
    ann.close()
    own = a["depth"]
    expected = (own > 0) & ((prop_depth == 0) | (own <= prop_depth))
    assert 0 < expected.sum() < (own > 0).sum()  # the box covers part of the object
    np.testing.assert_array_equal(a["mask_visib"], expected)
    assert a["gt_info"]["px_count_visib"] == expected.sum()


@pytest.mark.slow
def test_table_scenes_write_consistent_annotations(tmp_path):
    synthesis.synthesize(TABLE, str(tmp_path), 4, seed=2, progress=False)
    scene = tmp_path / "train_pbr" / "000000"
    infos = bop.load_scene_gt_info(scene / "scene_gt_info.json")
    cams = bop.load_scene_camera(scene / "scene_camera.json")
    gts = bop.load_scene_gt(scene / "scene_gt.json")
    assert len(infos) == 4
    covered = 0
    with renderer.Renderer(320, 240) as r:  # each object alone: the independent computation
        for o in (1, 2, 3):
            r.add_color_model(o, demo.demo_mesh(o).vertices, demo.demo_mesh(o).faces)
        for im_id, insts in infos.items():
            depth = bop.load_depth(scene / "depth" / f"{im_id:06d}.png", cams[im_id].depth_scale)
            assert (depth > 0).mean() > 0.3  # the table fills much of the image
            for gt_id, i in enumerate(insts):
                g = gts[im_id][gt_id]
                m = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, False))
                mv = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, True))
                _, own = r.render_rgb([g.obj_id], [renderer.pose_matrix(g.R, g.t)],
                                      cams[im_id].K)
                # Visible: its own surface is the scene's front one, within the annotator's
                # 2 mm (an object standing on the table touches it); slack for surfaces of two
                # objects within 2 mm, which the annotator orders strictly.
                expected = (own > 0) & (own <= depth + 2.0 + cams[im_id].depth_scale)
                assert (m ^ (own > 0)).sum() <= 2
                assert (mv & ~expected).sum() <= 2
                assert (expected & ~mv).sum() <= 0.01 * max(int(expected.sum()), 1) + 2
                assert abs(i.px_count_visib - int(expected.sum())) <= (
                    0.01 * max(int(expected.sum()), 1) + 2)
                covered += int((m & ~mv).sum())
    assert covered > 0  # something (objects, distractors, occluders) hides some object


def test_table_only_settings_are_checked():
    with pytest.raises(ValueError, match="views='table'"):
        dataclasses.replace(TABLE, views="upper")
    with pytest.raises(ValueError, match="elevation"):
        dataclasses.replace(TABLE, elevation=(10.0, 120.0))
    with pytest.raises(ValueError, match="distance"):
        dataclasses.replace(TABLE, distance=(900.0, 500.0))


def test_a_model_without_colours_is_reported(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(50, 50, 50))
    box.export(tmp_path / "obj_000001.ply")
    msgs = synthesis.check_models(str(tmp_path), [1])
    assert len(msgs) == 1 and "obj_000001.ply" in msgs[0] and "flat colour" in msgs[0]


def test_camera_exposure_closed_form():
    # Two point lights (irradiance 2 and 1 on the table at the point looked at) and a
    # directional one (0.5): warm, cool and neutral.
    warm, cool = photo.kelvin_linear(2700), photo.kelvin_linear(9000)
    lights = [("point_at", warm, 2e6, np.zeros(3)), ("point_at", cool, 1e6, np.zeros(3)),
              ("directional", np.ones(3), 0.5, np.array([0, 0, 1.0]))]
    irradiance, fill, amb = [2.0, 1.0, 0.5], 0.3, photo.kelvin_linear(5000)
    out, ambient = scenes.camera_exposure(lights, irradiance, fill, amb, white=0.9)
    direct = 3.5
    # auto exposure: a white Lambertian surface facing up reads albedo / pi x irradiance plus
    # albedo x ambient; after the scale that is `white` in luminance
    k = out[0][2] / lights[0][2]
    assert all(np.isclose(o[2] / l[2], k) for o, l in zip(out, lights))
    gains = out[0][1] / warm
    np.testing.assert_allclose(out[1][1] / cool, gains)
    mean = (2.0 * warm + 1.0 * cool + 0.5 * np.ones(3) + fill * direct * amb) / (direct * 1.3)
    luma = np.array([0.2126, 0.7152, 0.0722])
    np.testing.assert_allclose(mean * gains, mean @ luma)  # white balance: the mean is grey
    np.testing.assert_allclose(np.asarray(ambient), fill * direct / np.pi * amb * gains * k)
    # the white surface's reading, per channel, from the lights as the renderer gets them
    reading = sum(e * k * np.asarray(o[1]) for e, o in zip(irradiance, out)) / np.pi
    reading = reading + np.asarray(ambient)
    np.testing.assert_allclose(reading, 0.9, rtol=1e-9)


def test_camera_exposure_removes_one_light_s_cast():
    # a white box under one warm light: as rendered without white balance it is orange, with
    # the camera's white balance it is grey (within a few levels)
    import trimesh

    box = trimesh.creation.box(extents=(200.0, 200.0, 200.0))
    Kc = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    lights = [("directional", photo.kelvin_linear(2700), 2.0, (0, 0, 1))]
    with renderer.Renderer(160, 120) as r:
        r.add_color_model("box", box.vertices, box.faces,
                          np.full((len(box.vertices), 3), 230, np.uint8))
        pose = [renderer.pose_matrix(np.eye(3), [0, 0, 800])]
        raw, depth = r.render_rgb(["box"], pose, Kc, lights, (0.0, 0.0, 0.0))
        wb, ambient = scenes.camera_exposure(lights, [2.0], 0.2, photo.kelvin_linear(2700))
        balanced, _ = r.render_rgb(["box"], pose, Kc, wb, ambient)
    a, b = raw[depth > 0].astype(float).mean(0), balanced[depth > 0].astype(float).mean(0)
    assert a[0] - a[2] > 80  # orange
    assert np.ptp(b) < 4, b  # grey


def test_camera_lights_use_the_same_draws():
    # camera=True changes what the draws mean, not which numbers are drawn: the rest of an
    # image (background, camera effects) stays the same for either setting
    R = np.eye(3)
    for seed in range(5):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        la, _ = scenes.sample_table_lights(a, R, np.array([0, 0, 800.0]))
        lb, _ = scenes.sample_table_lights(b, R, np.array([0, 0, 800.0]), camera=True)
        assert len(la) == len(lb) and a.random() == b.random()

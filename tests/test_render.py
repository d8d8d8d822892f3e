"""render: code maps against trimesh ray casts, pixel conventions, masks, files."""

import numpy as np
import pytest
import trimesh

from zebrajax.formats import codemap
from zebrajax.rendering import annotate
from zebrajax.rendering import renderer
from zebrajax.surface import demo

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _pose(seed=0, z=600.0):
    rng = np.random.default_rng(seed)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    return R, np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), z])


@pytest.fixture(scope="module")
def drill():
    m = demo.demo_mesh(3)
    codes = np.random.default_rng(1).integers(0, 2**16, m.num_faces)
    r = renderer.Renderer(640, 480)
    r.add_code_model("drill", m.vertices, m.faces, codes)
    yield m, codes, r
    r.close()


def test_code_map_equals_ray_cast(drill):
    m, face_codes, r = drill
    R, t = _pose(0)
    codes, depth = r.render_codes("drill", R, t, K)
    obj = codes >= 0
    assert obj.sum() > 5000
    np.testing.assert_array_equal(obj, depth > 0)
    # Rays through OpenCV pixel centres (u, v integers), in the camera frame.
    rng = np.random.default_rng(2)
    ys, xs = np.nonzero(obj)
    pick = rng.choice(len(ys), 600, replace=False)
    bys, bxs = np.nonzero(~obj)
    bpick = rng.choice(len(bys), 200, replace=False)
    ys = np.concatenate([ys[pick], bys[bpick]])
    xs = np.concatenate([xs[pick], bxs[bpick]])
    dirs = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(len(xs))], 1)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    posed = trimesh.Trimesh(m.vertices @ R.T + t, m.faces, process=False)
    loc, ray_idx, tri = posed.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
    hit = np.zeros(len(xs), bool)
    hit[ray_idx] = True
    face = np.full(len(xs), -1)
    face[ray_idx] = tri
    zhit = np.zeros(len(xs))
    zhit[ray_idx] = loc[:, 2]
    # Silhouette: the same pixels are covered (edge pixels may differ by rounding).
    assert (hit == obj[ys, xs]).mean() >= 0.99
    both = hit & obj[ys, xs]
    agree = face_codes[face[both]] == codes[ys[both], xs[both]]
    assert agree.mean() >= 0.99
    # Every disagreement is an edge pixel: the rendered code belongs to a face that shares a
    # vertex with the face the ray hit.
    vf = posed.vertex_faces
    for i in np.flatnonzero(both)[~agree]:
        neighbours = np.unique(np.concatenate([vf[v][vf[v] >= 0] for v in m.faces[face[i]]]))
        assert codes[ys[i], xs[i]] in set(face_codes[neighbours].tolist())
    # Depth is z along the optical axis, equal to the ray hit's z.
    np.testing.assert_allclose(depth[ys[both], xs[both]][agree], zhit[both][agree], atol=0.01)


def test_every_pixel_holds_one_valid_code(drill):
    m, face_codes, r = drill
    valid = set(face_codes.tolist())
    for seed in range(3):
        codes, _ = r.render_codes("drill", *_pose(seed, 450.0), K)
        got = np.unique(codes[codes >= 0])
        assert len(got) > 100
        assert set(got.tolist()) <= valid  # no blended colours at silhouettes or edges


def test_background_is_distinct_from_code_zero():
    m = demo.demo_mesh(2)
    with renderer.Renderer(320, 240) as r:
        r.add_code_model("zeros", m.vertices, m.faces, np.zeros(m.num_faces, np.int64))
        Kc = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
        codes, depth = r.render_codes("zeros", np.eye(3), np.array([0, 0, 700.0]), Kc)
    assert (codes == 0).sum() > 1000
    np.testing.assert_array_equal(codes == 0, depth > 0)
    assert set(np.unique(codes).tolist()) == {codemap.BACKGROUND, 0}


def test_pixel_conventions_differ_by_half_a_pixel(drill):
    m, face_codes, _ = drill
    R, t = _pose(4)
    with renderer.Renderer(640, 480, pixel_center="bop") as rb:
        rb.add_code_model("d", m.vertices, m.faces, face_codes)
        bop_codes, _ = rb.render_codes("d", R, t, K)
    K_shift = K.copy()
    K_shift[:2, 2] -= 0.5
    with renderer.Renderer(640, 480, pixel_center="opencv") as ro:
        ro.add_code_model("d", m.vertices, m.faces, face_codes)
        cv_codes, _ = ro.render_codes("d", R, t, K_shift)
        cv_plain, _ = ro.render_codes("d", R, t, K)
    np.testing.assert_array_equal(bop_codes, cv_codes)
    assert (bop_codes != cv_plain).sum() > 0


def test_arbitrary_size_and_behind_camera():
    m = demo.demo_mesh(1)
    with renderer.Renderer(333, 217) as r:
        r.add_mask_model("o", m.vertices, m.faces)
        Kc = np.array([[250.0, 0, 170], [0, 250.0, 100], [0, 0, 1]])
        d = r.render_depth("o", np.eye(3), np.array([0, 0, 500.0]), Kc)
        assert d.shape == (217, 333) and (d > 0).sum() > 100
        behind = r.render_depth("o", np.eye(3), np.array([0, 0, -500.0]), Kc)
        assert not behind.any()
        with pytest.raises(KeyError, match="not registered"):
            r.render_depth("nope", np.eye(3), np.zeros(3), Kc)


def test_rgb_channel_order():
    m = demo.demo_mesh(1)
    red = np.tile(np.array([220, 30, 20], np.uint8), (m.num_vertices, 1))
    with renderer.Renderer(320, 240) as r:
        r.add_color_model("red", m.vertices, m.faces, red)
        Kc = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
        rgb, depth = r.render_rgb(["red"], [renderer.pose_matrix(np.eye(3), [0, 0, 500])], Kc,
                                  lights=[("directional", (1, 1, 1), 3.0, (0, 0, 1))])
    px = rgb[depth > 0].astype(float).mean(0)
    assert px[0] > 2 * px[1] and px[0] > 2 * px[2]
    assert not rgb[depth == 0].any()


def test_visible_masks_partition_the_union():
    rng = np.random.default_rng(0)
    depths = [np.where(rng.random((40, 50)) < 0.5, rng.uniform(100, 900, (40, 50)), 0)
              for _ in range(4)]
    vis = annotate.visible_masks(depths)
    stack = np.stack(vis)
    assert stack.sum(0).max() == 1  # disjoint
    np.testing.assert_array_equal(stack.any(0), np.stack(depths).max(0) > 0)  # cover the union
    for i, v in enumerate(vis):  # the front-most object wins (brute force per pixel)
        for y, x in zip(*np.nonzero(v)):
            d = [dd[y, x] for dd in depths]
            assert d[i] == min(z for z in d if z > 0)


def test_bbox_convention():
    m = np.zeros((10, 10), bool)
    m[2:5, 3:9] = True  # x 3..8, y 2..4
    assert annotate.bbox_from_mask(m) == [3, 2, 5, 2]  # w = x_max - x_min (BOP toolkit)
    assert annotate.bbox_from_mask(m, offset=(4, 1)) == [-1, 1, 5, 2]
    assert annotate.bbox_from_mask(np.zeros((3, 3), bool)) == [-1, -1, -1, -1]


def test_code_map_file_round_trip(tmp_path):
    codes = np.full((5, 7), codemap.BACKGROUND, np.int32)
    codes[1, 1], codes[2, 3], codes[4, 6], codes[0, 0] = 0, 65535, 2**23 + 5, 1
    p = str(tmp_path / "c.png")
    codemap.write_code_map(p, codes)
    np.testing.assert_array_equal(codemap.read_code_map(p), codes)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        codemap.read_code_map(str(tmp_path / "missing.png"))
    assert not list(tmp_path.glob("*.tmp*"))


def _flat_box(renderer_, key, colour, size=200.0):
    import trimesh

    box = trimesh.creation.box(extents=(size, size, size))
    renderer_.add_color_model(key, box.vertices, box.faces,
                              np.tile(np.asarray(colour, np.uint8), (len(box.vertices), 1)))


@pytest.mark.parametrize("colour", [(150, 90, 50), (40, 60, 30), (255, 255, 255), (5, 12, 20),
                                    (128, 128, 128), (230, 200, 10)])
def test_vertex_colour_renders_as_itself_under_unit_ambient(colour):
    # The shader lights in linear RGB and writes pow(c, 1/2.2): a vertex colour that is not
    # decoded first renders paler ((150, 90, 50) came out as (200, 159, 122)).
    Kc = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    with renderer.Renderer(160, 120) as r:
        _flat_box(r, "box", colour)
        rgb, depth = r.render_rgb(["box"], [renderer.pose_matrix(np.eye(3), [0, 0, 800])], Kc,
                                  lights=(), ambient=(1.0, 1.0, 1.0))
    inside = rgb[depth > 0].astype(int)
    assert len(inside) > 1000
    assert np.abs(inside - np.asarray(colour)).max() <= 2, inside.mean(0)


def test_prop_vertex_colours_are_decoded_like_the_objects():
    import trimesh

    box = trimesh.creation.box(extents=(200.0, 200.0, 200.0))
    colour = np.array([150, 90, 50], np.uint8)
    prop = renderer.Prop(box.vertices, box.faces, renderer.pose_matrix(np.eye(3), [0, 0, 800]),
                         vertex_colors=np.tile(colour, (len(box.vertices), 1)))
    Kc = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    with renderer.Renderer(160, 120) as r:
        rgb, depth = r.render_rgb([], [], Kc, lights=(), ambient=(1.0, 1.0, 1.0), props=(prop,))
    assert np.abs(rgb[depth > 0].astype(int) - colour).max() <= 2


def test_display_to_linear_inverts_the_shader_gamma():
    x = np.arange(256, dtype=np.uint8)
    lin = renderer.display_to_linear(x)
    np.testing.assert_allclose(np.round(255 * lin ** (1 / 2.2)), x, atol=0.5)
    np.testing.assert_allclose(renderer.display_to_linear(np.array([0.5])), 0.5 ** 2.2,
                               rtol=1e-6)
    with pytest.raises(ValueError, match="uint8"):
        with renderer.Renderer(16, 16) as r:
            r.add_color_model("f", np.eye(3) * 10, np.array([[0, 1, 2]]),
                              np.ones((3, 3), np.float32))


@pytest.mark.parametrize("kelvin", [2700.0, 4500.0, 7500.0])
def test_light_colour_temperature_is_seen_in_its_own_colour(kelvin):
    # A white surface under one head light of kelvin_linear(T) shows kelvin_rgb(T)'s hue: the
    # rendered channels are (I * brdf * c_lin) ** (1 / 2.2) = (I * brdf) ** (1 / 2.2) * kelvin.
    from zebrajax.rendering import photo

    Kc = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    with renderer.Renderer(160, 120) as r:
        _flat_box(r, "box", (255, 255, 255))
        rgb, depth = r.render_rgb(["box"], [renderer.pose_matrix(np.eye(3), [0, 0, 800])], Kc,
                                  lights=[("directional", photo.kelvin_linear(kelvin), 1.0,
                                           (0, 0, 1))], ambient=(0.0, 0.0, 0.0))
    px = rgb[(depth > 0) & (rgb.max(-1) < 250)].astype(float)
    assert len(px) > 500
    want = photo.kelvin_rgb(kelvin)
    got = px.mean(0) / px.mean(0).max()
    np.testing.assert_allclose(got, want / want.max(), atol=0.03)


def test_lights_reach_the_shader_in_an_order_set_by_their_values():
    # pyrender keeps lights in sets (iteration by memory address): the order the shader sums
    # them in, and so a pixel's last bit, followed allocation history (gl.py, fix 4)
    from zebrajax.rendering.gl import load_pyrender

    pr = load_pyrender()
    specs = [(pr.PointLight, (1.0, 0.5, 0.2), 3e6, (0, -900, 100)),
             (pr.PointLight, (0.2, 0.5, 1.0), 2e6, (400, -800, 0)),
             (pr.DirectionalLight, (1.0, 1.0, 1.0), 2.0, (0, 0, 0)),
             (pr.PointLight, (0.9, 0.9, 0.9), 1e6, (-300, -700, 50))]
    orders = []
    for perm in ([0, 1, 2, 3], [3, 2, 1, 0], [2, 0, 3, 1]):
        scene = pr.Scene()
        for i in perm:
            cls, colour, intensity, pos = specs[i]
            pose = np.eye(4)
            pose[:3, 3] = pos
            scene.add(cls(color=colour, intensity=intensity), pose=pose)
        orders.append([(type(n.light).__name__, tuple(n.light.color)) for n in scene.light_nodes])
    assert orders[0] == orders[1] == orders[2]


def test_a_render_does_not_depend_on_the_renders_before_it():
    from zebrajax.rendering import photo

    m = demo.demo_mesh(1)
    colours = np.tile(np.array([180, 120, 60], np.uint8), (m.num_vertices, 1))
    Kc = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    pose = [renderer.pose_matrix(np.eye(3), [0, 0, 600])]
    lights = [("point", photo.kelvin_linear(t), 2e6 * (1 + i), d) for i, (t, d) in
              enumerate([(2700, (0.3, 0.4, 1)), (6500, (-0.5, 0.2, 1)), (4000, (0.1, -0.6, 1))])]
    lights.append(("directional", photo.kelvin_linear(5000), 1.3, (0.2, 0.3, 1)))
    with renderer.Renderer(160, 120) as r:
        r.add_color_model("o", m.vertices, m.faces, colours)
        first, _ = r.render_rgb(["o"], pose, Kc, lights, (0.1, 0.1, 0.1))
        for k in range(3):  # other scenes in between, the same lights in other orders
            r.render_rgb(["o"], pose, Kc, lights[k:] + lights[:k], (0.2, 0.1, 0.1))
            again, _ = r.render_rgb(["o"], pose, Kc, lights[::-1], (0.1, 0.1, 0.1))
            np.testing.assert_array_equal(again, first)

"""predict: the full inference path (crop -> outputs -> device lookup -> inverse mapping -> PnP
callback) recovers a known pose when the network is replaced by the exact rendered code map."""

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from zebrajax import config
from zebrajax import predict
from zebrajax.data import crops
from zebrajax.evaluation import label_net
from zebrajax.evaluation import metrics
from zebrajax.pose import pnp
from zebrajax.rendering import renderer
from zebrajax.surface import demo
from zebrajax.surface import encoding

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def enc():
    return encoding.encode_mesh(demo.demo_mesh(1), bits=16, seed=0)


def _render(enc, R, t, size=(640, 480)):
    with renderer.Renderer(*size) as r:
        r.add_code_model("o", enc.vertices, enc.faces, enc.face_codes)
        codes, _ = r.render_codes("o", R, t, K)
    return codes


def oracle(code_map, bits):
    """An apply_fn that crops the ground-truth code map with the affine actually applied."""
    return label_net.label_apply_fn(code_map, bits)


def _bbox(code_map):
    ys, xs = np.nonzero(code_map >= 0)
    return np.array([xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()], float)


def _pose(seed, t):
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(seed).random(3))[:3, :3]
    return R, np.asarray(t, float)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["crop_square_resize", "crop_resize"])
@pytest.mark.parametrize("case", ["centre", "wide_box", "tall_box", "border"])
def test_code_map_oracle_recovers_the_pose(enc, method, case):
    t = {"centre": [10, -20, 650], "wide_box": [0, 0, 600], "tall_box": [0, 0, 600],
         "border": [-290, -185, 600]}[case]
    R, t = _pose(3, t)
    code_map = _render(enc, R, t)
    box = _bbox(code_map)
    if case == "wide_box":
        box = box + [-40, 0, 80, 0]  # non-square detections around the object
    elif case == "tall_box":
        box = box + [0, -30, 0, 60]
    if case == "border":
        assert box[0] < 5 or box[1] < 5  # the object touches the border: the crop leaves the image
    pred = predict.Predictor(oracle(code_map, 16), enc, {"crop_method": method, "padding": 1.5})
    (pose,) = pred.predict(np.zeros((480, 640, 3), np.uint8), K, [box])
    assert pose.ok, pose.reason
    assert metrics.re(pose.R, R) < 0.1
    assert metrics.te(pose.t, t) < 1.0
    assert pose.inliers > 0.9 * pose.correspondences


def test_ignore_bits_uses_prefix_tables(enc):
    R, t = _pose(5, [0, 0, 600])
    code_map = _render(enc, R, t)
    pred = predict.Predictor(oracle(code_map, 16), enc)
    errs = []
    diameter = float(np.linalg.norm(np.ptp(enc.vertices, axis=0)))
    for k in (0, 6, 10):
        (p,) = pred.predict(np.zeros((480, 640, 3), np.uint8), K, [_bbox(code_map)], ignore_bits=k)
        assert p.ok
        errs.append(metrics.add(p.R, p.t, R, t, enc.vertices))
    # 10 bits still pass ADD at 0.1 x diameter (paper Fig. 4b); fewer bits, coarser poses.
    assert errs[0] < 1.0 and errs[1] < 0.1 * diameter
    assert errs[2] > errs[1] > errs[0]


def test_failures_are_flags_not_exceptions(enc):
    empty = np.full((480, 640), -1, np.int32)
    pred = predict.Predictor(oracle(empty, 16), enc)
    poses = pred.predict(np.zeros((480, 640, 3), np.uint8), K, [[100, 100, 50, 50], [0, 0, 10, 10]],
                         scores=[0.9, 0.1])
    assert [p.ok for p in poses] == [False, False]
    assert poses[0].reason == "empty mask" and poses[0].score == 0.9
    assert pred.predict(np.zeros((480, 640, 3), np.uint8), K, np.zeros((0, 4))) == []


def test_solvers_agree_and_are_deterministic():
    rng = np.random.default_rng(0)
    P = rng.uniform(-60, 60, (1500, 3))
    R, t = _pose(1, [20, -10, 700])
    uv = metrics.project(K, metrics.transform_points(R, t, P))
    uv[:450] += rng.uniform(-60, 60, (450, 2))  # 30 % outliers
    uv[450:] += rng.normal(0, 0.3, (1050, 2))
    for name in pnp.SOLVERS:
        cfg = pnp.SolverConfig.from_defaults(solver=name, iterations=150 if name == "ransac_epnp" else 400)
        R1, t1, n1, r1 = pnp.solve_host(P, uv, K, cfg)
        R2, t2, n2, r2 = pnp.solve_host(P, uv, K, cfg)
        assert r1 == 0 and n1 > 900, name
        assert metrics.re(R1, R) < 0.1 and metrics.te(t1, t) < 1.5, name
        np.testing.assert_array_equal(R1, R2)
        np.testing.assert_array_equal(t1, t2)
    # The seed drives USAC's sampling; OpenCV's classic RANSAC has its own fixed generator.
    uv_noisy = uv + rng.normal(0, 2.0, uv.shape)
    for name, seed_matters in (("ransac_epnp", False), ("magsac", True)):
        ts = {tuple(pnp.solve_host(P, uv_noisy, K, pnp.SolverConfig.from_defaults(solver=name, seed=s,
                                                                    threshold=3.0))[1])
              for s in (0, 1, 7)}
        assert (len(ts) > 1) == seed_matters, (name, ts)
    R3, t3, n3, r3 = pnp.solve_host(P[:4], uv[:4], K, pnp.SolverConfig.from_defaults())
    assert r3 == 1 and pnp.FAIL_REASONS[r3] == "too few correspondences"


def test_threshold_in_output_cells():

    # A 90 x 60 px box, padded 1.5 -> a 135 px square crop, to a 64 px input / 32 px output map:
    # one output cell covers 135 / 32 image pixels.
    box = crops.pad_box(np.array([100.0, 80.0, 90.0, 60.0]), 1.5)
    _, a_out = crops.crop_affines(box, 64, "crop_square_resize", (640, 480))
    ppc = float(pnp.px_per_cell(jnp.asarray(a_out)))
    assert ppc == pytest.approx(135.0 / 32, rel=1e-5)
    # The same correspondences, solved with 1.5 cells and with 1.5 * 135 / 32 image px.
    rng = np.random.default_rng(3)
    P = rng.uniform(-60, 60, (800, 3))
    R, t = _pose(1, [20, -10, 700])
    uv = metrics.project(K, metrics.transform_points(R, t, P)) + rng.normal(0, 3.0, (800, 2))
    cells = pnp.SolverConfig.from_defaults(threshold=1.5, threshold_units="output")
    pixels = pnp.SolverConfig.from_defaults(threshold=1.5 * 135.0 / 32)
    got, want = pnp.solve_host(P, uv, K, cells, ppc), pnp.solve_host(P, uv, K, pixels)
    np.testing.assert_array_equal(got[0], want[0])
    assert got[2] == want[2]
    # In image units the scale is ignored; 2 px finds fewer inliers than 6.3 px in 3 px noise.
    small = pnp.solve_host(P, uv, K, pnp.SolverConfig.from_defaults(threshold=1.5), ppc)
    assert small[2] < got[2]
    with pytest.raises(ValueError, match="threshold_units"):
        pnp.SolverConfig.from_defaults(threshold_units="mm")
    with pytest.raises(ValueError, match="threshold must be > 0"):
        pnp.SolverConfig.from_defaults(threshold=0.0)


def test_sqpnp_refinement_removes_the_depth_bias_of_noisy_3d_points():
    """Noise on the 3D points (wrong code bits) biases the image-space LM fit far away: the
    fitted scale f/z of x ~ f X / z is attenuated by var(X) / (var(X) + sigma^2), errors in the
    variables, so z grows by z sigma^2 / var(X).  SQPnP's object-space error has no such bias."""
    Kq = np.array([[286.0, 0.0, 160.0], [0.0, 287.0, 120.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    t = np.array([10.0, -5.0, 360.0])
    sigma, half = 10.0, 50.0
    dz = {"lm": [], "sqpnp": []}
    for _ in range(12):
        P = rng.uniform(-half, half, (600, 3))
        uv = metrics.project(Kq, metrics.transform_points(np.eye(3), t, P))
        noisy = P + rng.normal(0.0, sigma, P.shape)
        for refine in dz:
            cfg = pnp.SolverConfig.from_defaults(threshold=1000.0, refine=refine)  # every point an inlier
            _, t_est, _, reason = pnp.solve_host(noisy, uv, Kq, cfg)
            assert reason == 0
            dz[refine].append(t_est[2] - t[2])
    var = (2 * half) ** 2 / 12.0  # of a uniform coordinate
    attenuation = t[2] * sigma**2 / var  # 43 mm
    assert np.mean(dz["lm"]) == pytest.approx(attenuation, rel=0.15)
    assert abs(np.mean(dz["sqpnp"])) < 0.1 * attenuation
    with pytest.raises(ValueError, match="refine"):
        pnp.SolverConfig.from_defaults(refine="gauss-newton")


def test_solver_from_config(enc):

    c = config.base()
    assert pnp.from_config(c) == pnp.SolverConfig.from_defaults()  # the paper's: RANSAC/EPnP, 2 px, 150
    config.apply_overrides(c, ["pnp.threshold=1.5", "pnp.threshold_units=output",
                               "pnp.iterations=300", "pnp.refine=sqpnp"])
    got = pnp.from_config(c, "magsac")
    assert (got.solver, got.threshold, got.threshold_units, got.iterations, got.refine) == (
        "magsac", 1.5, "output", 300, "sqpnp")
    old = config.restore({"net": {"bits": 8}})  # saved before the pnp section
    assert pnp.from_config(old) == pnp.SolverConfig.from_defaults()
    c.pnp.threshold_units = "cm"
    with pytest.raises(ValueError, match="threshold_units"):
        pnp.from_config(c)
    # A predictor solves with its training config's section unless told otherwise.
    empty = np.full((480, 640), -1, np.int32)
    pred = predict.Predictor(oracle(empty, 16), enc, {"pnp": {"refine": "sqpnp"}})
    image = np.zeros((480, 640, 3), np.uint8)
    pred.predict(image, K, [[100, 100, 50, 50]])
    pred.predict(image, K, [[100, 100, 50, 50]], solver="magsac")
    assert [(k[0].solver, k[0].refine) for k in pred._post] == [("ransac_epnp", "sqpnp"),
                                                            ("magsac", "sqpnp")]


def test_callback_under_jit_and_vmap():
    import jax

    rng = np.random.default_rng(1)
    P = rng.uniform(-60, 60, (2, 300, 3)).astype(np.float32)
    R, t = _pose(2, [0, 0, 500])
    uv = np.stack([metrics.project(K, metrics.transform_points(R, t, p)) for p in P]).astype(np.float32)
    valid = np.ones((2, 300), bool)
    valid[1] = False  # the second ROI is empty: ok=False, no exception
    f = jax.jit(jax.vmap(lambda a, b, v: pnp.solve_pnp(a, b, v, jnp.asarray(K, jnp.float32),
                                                            pnp.SolverConfig.from_defaults())))
    Rs, ts, ns, reasons = f(P, uv, valid)
    assert int(reasons[0]) == 0 and metrics.re(np.asarray(Rs[0]), R) < 0.05
    assert int(reasons[1]) == 1 and int(ns[1]) == 0

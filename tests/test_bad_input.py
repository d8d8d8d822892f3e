"""Bad input to predict: every case ends in a clear ValueError or ok=False with a reason, never
a traceback from inside and never ok=True on nonsense (hypothesis over the input classes)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zebrajax import predict
from zebrajax.evaluation import label_net
from zebrajax.rendering import renderer
from zebrajax.surface import demo, encoding

K = np.array([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])
R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
T0 = np.array([20.0, -10.0, 600.0])


@pytest.fixture(scope="module")
def setup():
    enc = encoding.encode_mesh(demo.demo_mesh(1), bits=10, seed=0)
    with renderer.Renderer(640, 480) as r:
        r.add_code_model("o", enc.vertices, enc.faces, enc.face_codes)
        codes, _ = r.render_codes("o", R0, T0, K)
    ys, xs = np.nonzero(codes >= 0)
    box = np.array([xs.min(), ys.min(), np.ptp(xs), np.ptp(ys)], float)
    pred = predict.Predictor(label_net.label_apply_fn(codes, 10), enc, {"padding": 1.5})
    return pred, box


IMG = np.zeros((480, 640, 3), np.uint8)


def test_the_good_case_is_ok(setup):
    pred, box = setup
    (p,) = pred.predict(IMG, K, [box])
    assert p.ok and abs(p.t[2] - T0[2]) < 5


BAD_IMAGES = {
    "none": None, "1-D": np.zeros(10, np.uint8), "chw": np.zeros((3, 480, 640), np.uint8),
    "rgba": np.zeros((480, 640, 4), np.uint8), "int64": np.zeros((480, 640, 3), np.int64),
    "uint16": np.zeros((480, 640, 3), np.uint16), "bool": np.zeros((480, 640, 3), bool),
    "float 0-255": np.full((480, 640, 3), 200.0), "nan": np.full((480, 640, 3), np.nan),
    "empty": np.zeros((0, 640, 3), np.uint8), "2 channels": np.zeros((480, 640, 2), np.uint8),
    "strings": np.array([["a"]]),
}


@pytest.mark.parametrize("name", list(BAD_IMAGES))
def test_bad_images_are_a_clear_error(setup, name):
    pred, box = setup
    with pytest.raises(ValueError, match="image"):
        pred.predict(BAD_IMAGES[name], K, [box])


def test_accepted_image_forms(setup):
    pred, box = setup
    for img in (IMG[:, :, 0], IMG[:, :, :1], IMG.astype(np.float32) / 255.0):
        (p,) = pred.predict(img, K, [box])
        assert p.ok, p.reason


BAD_K = {"shape": np.eye(4), "nan": np.where(np.eye(3) > 0, np.nan, 0),
         "negative focal": np.diag([-500.0, 500.0, 1.0]), "zero focal": np.diag([0.0, 500, 1]),
         "last row": np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 2]]), "text": "K"}


@pytest.mark.parametrize("name", list(BAD_K))
def test_bad_K_is_a_clear_error(setup, name):
    pred, box = setup
    with pytest.raises(ValueError, match="K"):
        pred.predict(IMG, BAD_K[name], [box])


def test_bad_box_arrays_and_scores_are_clear_errors(setup):
    pred, box = setup
    for boxes in ([[1, 2, 3]], np.zeros((2, 5)), "box", [[1, 2, "x", 4]]):
        with pytest.raises(ValueError, match="boxes"):
            pred.predict(IMG, K, boxes)
    for scores in ([0.5], [0.5, np.nan], "hi"):
        with pytest.raises(ValueError, match="scores"):
            pred.predict(IMG, K, [box, box], scores)


finite = st.floats(-1e4, 1e4, allow_nan=False)
bad_box = st.one_of(
    st.tuples(st.just(np.nan), finite, finite, finite),
    st.tuples(finite, finite, st.floats(-100, 0.99), st.floats(1, 300)),  # width < 1 px
    st.tuples(st.floats(640, 1e5), st.floats(0, 400), st.floats(1, 300), st.floats(1, 300)),
    st.tuples(st.floats(-1e5, -301), st.floats(0, 400), st.floats(1, 300), st.floats(1, 300)),
    st.tuples(finite, st.just(np.inf), st.floats(1, 50), st.floats(1, 50)),
)


@settings(max_examples=25, deadline=None)
@given(bad=bad_box, where=st.integers(0, 2))
def test_a_bad_box_fails_alone(setup, bad, where):
    pred, box = setup
    boxes = [box, box]
    boxes.insert(where, np.array(bad, float))
    poses = pred.predict(IMG, K, boxes, scores=[0.3, 0.2, 0.1])
    assert len(poses) == 3
    assert not poses[where].ok and "box" in poses[where].reason
    assert poses[where].score == [0.3, 0.2, 0.1][where]
    others = [p for i, p in enumerate(poses) if i != where]
    assert all(p.ok for p in others), [p.reason for p in others]


@settings(max_examples=20, deadline=None)
@given(x=st.floats(0, 630), y=st.floats(0, 470), w=st.floats(1, 60), h=st.floats(1, 60))
def test_boxes_away_from_the_object_are_never_ok_nonsense(setup, x, y, w, h):
    """A box that misses the object: either no pose, or a pose that lies in front of the camera
    and projects near the box (never a pose behind the camera or far from its box)."""
    pred, _ = setup
    (p,) = pred.predict(IMG, K, [[x, y, w, h]])
    if p.ok:
        assert p.t[2] > 0
        u, v = K[0, 0] * p.t[0] / p.t[2] + K[0, 2], K[1, 1] * p.t[1] / p.t[2] + K[1, 2]
        assert x - w <= u <= x + 2 * w and y - h <= v <= y + 2 * h
    else:
        assert p.reason


def test_pose_checks():
    box = np.array([100.0, 100.0, 50.0, 50.0])
    assert predict.pose_problem(np.eye(3), np.array([0.0, 0, -5]), K, box).startswith("pose puts")
    assert "away from its box" in predict.pose_problem(np.eye(3), np.array([0.0, 0, 500]), K, box)
    assert predict.pose_problem(np.eye(3), np.array([np.nan, 0, 500]), K, box) == "pose is not finite"
    # the box centre at depth 500: fine
    u, v = 125.0, 125.0
    t = np.array([(u - K[0, 2]) * 500 / K[0, 0], (v - K[1, 2]) * 500 / K[1, 1], 500.0])
    assert predict.pose_problem(np.eye(3), t, K, box) == ""

"""``python -m zebrajax.predict RUN --images ... --detections ... --out OUT``: photos in, a BOP19
CSV, poses.json and one overlay per image out; bad input named before any work."""

import json
import pathlib
import sys

import cv2
import numpy as np
import pytest

from zebrajax import predict
from zebrajax.evaluation import metrics
from zebrajax.formats import results
from zebrajax.pose import photos
from tests.test_predict import K, _bbox, _pose, _render, oracle

TOOLKIT = pathlib.Path(__file__).resolve().parents[2] / "shared" / "vendor" / "bop_toolkit"


@pytest.fixture(scope="module")
def enc():
    from zebrajax.surface import demo, encoding
    return encoding.encode_mesh(demo.demo_mesh(1), bits=12, seed=0)


@pytest.fixture
def scene(tmp_path, enc):
    """A BOP scene folder with two photos (ids 5 and 7) and its scene_camera.json; obj 1 at a
    known pose in image 5; detections of obj 1 (image 5), of obj 99 (image 7, not held) and
    of an image not given."""
    R, t = _pose(4, [15, -10, 640])
    code_map = _render(enc, R, t)
    root = tmp_path / "test" / "000002"
    (root / "rgb").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for im in (5, 7):
        img = rng.integers(0, 255, (480, 640, 3), np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{im:06d}.png"), img)
    cams = {str(im): {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0} for im in (5, 7)}
    (root / "scene_camera.json").write_text(json.dumps(cams))
    box = _bbox(code_map)
    dets = [{"scene_id": 2, "image_id": 5, "category_id": 1, "score": 0.8,
             "bbox": box.tolist(), "time": 0.1},
            {"scene_id": 2, "image_id": 7, "category_id": 99, "score": 0.9,
             "bbox": [10, 10, 50, 40], "time": 0.1},
            {"scene_id": 2, "image_id": 7, "category_id": 1, "score": 0.3,
             "bbox": [600, 10, 30, 30], "time": 0.1},
            {"scene_id": 2, "image_id": 9, "category_id": 1, "score": 0.9,
             "bbox": [10, 10, 50, 40], "time": 0.1}]
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    pred = predict.Predictor(oracle(code_map, 12), enc, {"padding": 1.5}, obj_id=1)
    return {"root": root, "R": R, "t": t, "pred": pred, "dets": tmp_path / "dets.json",
            "code_map": code_map}


def _main(monkeypatch, scene, *extra):
    monkeypatch.setattr(predict, "load", lambda *a, **k: scene["pred"])
    out = scene["root"].parents[1] / "out"
    rc = predict.main(["RUN", "--images", str(scene["root"]), "--detections",
                       str(scene["dets"]), "--out", str(out), *extra])
    return rc, out


def test_photos_in_poses_and_overlays_out(monkeypatch, scene, capsys):
    rc, out = _main(monkeypatch, scene)
    io = capsys.readouterr()
    assert rc == 0, io.err
    assert "obj 99 (1)" in io.err and "holds [1]" in io.err  # the skipped object, named
    assert "posed 1 of 2 detections in 2 images" in io.out
    rows = results.read_bop_csv(str(out / "poses.csv"))
    (row,) = rows  # the oracle's pose; the box at the border of image 7 fails (left out)
    assert (row["scene_id"], row["im_id"], row["obj_id"]) == (2, 5, 1)
    assert metrics.re(row["R"], scene["R"]) < 1.0 and metrics.te(row["t"], scene["t"]) < 5.0
    assert row["score"] == pytest.approx(0.8) and row["time"] > 0
    every = json.loads((out / "poses.json").read_text())
    assert [(r["im_id"], r["ok"]) for r in every] == [(5, True), (7, False)]
    assert every[1]["reason"]
    for im in (5, 7):  # one overlay per image, the photo's size
        pic = cv2.imread(str(out / "overlays" / f"{im:06d}.png"))
        assert pic.shape == (480, 640, 3)
    # The overlay draws the estimate's contour where the object's silhouette edge is.
    photo = cv2.imread(str(scene["root"] / "rgb" / "000005.png"))
    pic = cv2.imread(str(out / "overlays" / "000005.png"))
    changed = np.any(pic != photo, axis=2)
    sil = (scene["code_map"] >= 0).astype(np.uint8)
    edge = sil - cv2.erode(sil, np.ones((3, 3), np.uint8))
    assert changed[edge > 0].mean() > 0.8  # the contour lies on the silhouette's edge
    assert changed[cv2.erode(sil, np.ones((15, 15), np.uint8)) > 0].mean() < 0.2


@pytest.mark.skipif(not TOOLKIT.is_dir(), reason="needs ../shared/vendor/bop_toolkit")
def test_the_bop_toolkit_reads_the_csv(monkeypatch, scene):
    sys.path.insert(0, str(TOOLKIT))
    try:
        from bop_toolkit_lib import inout
    finally:
        sys.path.remove(str(TOOLKIT))
    rc, out = _main(monkeypatch, scene)
    assert rc == 0
    (est,) = inout.load_bop_results(str(out / "poses.csv"))
    assert (est["scene_id"], est["im_id"], est["obj_id"]) == (2, 5, 1)
    assert metrics.re(est["R"], scene["R"]) < 1.0


def test_min_score_and_no_overlays(monkeypatch, scene, capsys):
    rc, out = _main(monkeypatch, scene, "--min-score", "0.5", "--no-overlays")
    assert rc == 0
    assert "posed 1 of 1 detections" in capsys.readouterr().out
    assert not (out / "overlays").exists()


@pytest.mark.parametrize("case", ["no_camera", "camera_lacks_image", "unreadable",
                                  "detections_elsewhere", "bad_name", "bad_K", "both"])
def test_bad_input_is_named_before_any_work(monkeypatch, scene, capsys, tmp_path, case):
    root, extra = scene["root"], []
    if case == "no_camera":
        (root / "scene_camera.json").unlink()
    elif case == "camera_lacks_image":
        only5 = {"5": {"cam_K": K.reshape(-1).tolist()}}
        (root / "scene_camera.json").write_text(json.dumps(only5))
    elif case == "unreadable":
        (root / "rgb" / "000007.png").write_bytes(b"not an image")
    elif case == "detections_elsewhere":
        scene["dets"].write_text(json.dumps([{"scene_id": 3, "image_id": 5, "category_id": 1,
                                              "score": 1.0, "bbox": [1, 1, 5, 5]}]))
    elif case == "bad_name":
        cv2.imwrite(str(root / "rgb" / "photo.png"), np.zeros((4, 4, 3), np.uint8))
    elif case == "bad_K":
        extra = ["--K", "572,573,320"]
    elif case == "both":
        extra = ["--K", "572,573,320,240", "--camera", str(root / "scene_camera.json")]
    rc, out = _main(monkeypatch, scene, *extra)
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert not (out / "poses.csv").exists()  # nothing was posed
    want = {"no_camera": "000005.png: no camera", "camera_lacks_image": "no camera for image 7",
            "unreadable": "000007.png: not an image", "detections_elsewhere": "names none of",
            "bad_name": "photo.png: cannot tell its image id", "bad_K": "--K: expected",
            "both": "not both"}[case]
    assert want in err, err


def test_image_ids_and_cameras(tmp_path):
    assert photos.image_ids("/d/lmo/test/000002/rgb/000156.png") == (2, 156)
    assert photos.image_ids("/photos/000042.jpg") == (0, 42)
    assert photos.image_ids("/photos/rgb/000042.jpg") == (0, 42)  # no scene folder
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"fx": 500.0, "fy": 501.0, "cx": 320.0, "cy": 240.0,
                               "width": 640, "height": 480}))
    (k1, k2) = photos.cameras_for(["a", "b"], [(0, 1), (0, 2)], str(cam), None)
    np.testing.assert_array_equal(k1, [[500, 0, 320], [0, 501, 240], [0, 0, 1]])
    assert k2 is k1
    np.testing.assert_array_equal(photos.parse_K("1,2,3,4"), [[1, 0, 3], [0, 2, 4], [0, 0, 1]])
    with pytest.raises(ValueError, match="scenes \\[1, 2\\]"):
        sc = tmp_path / "scene_camera.json"
        sc.write_text(json.dumps({"1": {"cam_K": K.reshape(-1).tolist()}}))
        photos.cameras_for(["a", "b"], [(1, 1), (2, 1)], str(sc), None)

"""evaluate: the real LM-O geometry check, detection files, the network path end to end."""

import json
import pathlib
import re
import shutil

import numpy as np
import pytest

from zebrajax import config
from zebrajax import evaluate
from zebrajax import predict
from zebrajax import train
from zebrajax.formats import detections, results
from zebrajax.evaluation import report
from zebrajax.evaluation import scoring
from zebrajax.surface import codes as codes_lib
from tests.test_bop_toolkit import toolkit_ar_on_csv

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_real_lmo_geometry_with_ground_truth_codes(lmo_root, tmp_path, bop_toolkit):
    """With ground-truth code maps in place of the network, every BOP19 target of the 10 real
    LM-O images (77; 79 instances have visib_fract > 0.1) passes ADD(-S) (real cameras, real
    meshes); the BOP toolkit's own steps on the CSV give our AR_MSSD / AR_MSPD."""
    data = tmp_path / "lmo"
    shutil.copytree(lmo_root, data)
    files = sorted(p.relative_to(data) for p in data.rglob("*"))
    assert not list(data.rglob("mask_visib"))  # the subset has no masks: they get rendered
    cfg = config.load(str(ROOT / "experiments" / "lmo.py"), [f"dataset_root={data}"])
    res = report.run(cfg, str(tmp_path / "run"), codes_from_labels=True, progress=False)
    assert sorted(p.relative_to(data) for p in data.rglob("*")) == files  # nothing written there
    assert res["targets"] == "bop19" and res["mean"]["instances"] == 77
    assert res["mean"]["bop19"]["targets"] == 77 and res["mean"]["bop19"]["ar_mssd"] > 0.99
    for obj, v in res["objects"].items():
        assert v["add_s_recall"] == 1.0, (obj, v)
        assert v["failed"] == 0
    out = tmp_path / "run" / "eval_test_labels"
    saved = json.loads((out / "results.json").read_text())
    assert saved["mean"]["add_s_recall"] == 1.0 and saved["symmetric_obj_ids"] == [10, 11]
    csv = (out / "zebrajax_lmo-test.csv").read_text().splitlines()
    assert csv[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(csv) == 1 + 77
    assert list((out / "pictures").glob("*_pose.png"))
    want = toolkit_ar_on_csv(bop_toolkit, str(data), str(out / "zebrajax_lmo-test.csv"),
                             cfg.objects)
    b19 = res["mean"]["bop19"]
    assert want["targets"] == b19["targets"] == 77 and b19["pooling"] == "bop19"
    assert abs(b19["ar_mssd"] - want["ar_mssd"]) <= 1e-9
    assert abs(b19["ar_mspd"] - want["ar_mspd"]) <= 1e-9
    # A truncated test image, then a missing one: errors that name the file (labels are done).
    rgb = data / "test" / "000002" / "rgb" / "000003.png"
    whole = rgb.read_bytes()
    rgb.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError, match=r"000003\.png: truncated PNG"):
        report.run(cfg, str(tmp_path / "run"), codes_from_labels=True, progress=False)
    rgb.unlink()
    with pytest.raises(FileNotFoundError, match=r"000002/rgb/000003"):
        report.run(cfg, str(tmp_path / "run"), codes_from_labels=True, progress=False)


def test_detection_formats(lmo_root):
    det_dir = lmo_root.parent.parent / "lmo-detections"
    if not det_dir.is_dir():
        pytest.skip(f"shared LM-O detections not found at {det_dir}; skipping")
    bop22 = detections.load_detections(str(det_dir / "maskrcnn_pbr_bop22_lmo-test_subset.json"))
    legacy = detections.load_detections(str(det_dir / "faster_rcnn_legacy_lmo-test_subset.json"))
    ims = {(2, i) for i in (3, 72, 156, 263, 368, 476, 571, 750, 801, 903)}
    assert set(bop22) == ims and set(legacy) == ims
    # The Mask R-CNN file also detects LM objects that are not in LM-O (bop-format.md §9.1).
    assert {d[0] for v in bop22.values() for d in v} - {1, 5, 6, 8, 9, 10, 11, 12}
    for v in legacy.values():
        for obj, box, score in v:
            assert box.shape == (4,) and box[2] > 0 and 0 <= score <= 1


def test_detections_and_errors_name_the_file(tmp_path):
    p = tmp_path / "d.json"
    p.write_text(json.dumps([{"scene_id": 1, "image_id": 2, "category_id": 3, "bbox": [1, 2, 3, 4],
                              "score": 0.5}]))
    d = detections.load_detections(str(p))
    assert d[(1, 2)][0][0] == 3 and d[(1, 2)][0][1].tolist() == [1, 2, 3, 4]
    # bad entries are skipped, each named with its index and reason; the good ones stay
    good = {"scene_id": 1, "image_id": 2, "category_id": 3, "bbox": [1, 2, 3, 4], "score": 0.5}
    p.write_text(json.dumps([{"scene_id": 1}, {**good, "bbox": [1, 2, float("nan"), 4]}, good,
                             {**good, "bbox": [1, 2, -3, 4]}, {**good, "score": None},
                             {**good, "bbox": [1, 2, 3]}]).replace("NaN", "NaN"))
    d, skipped = detections.load_detections_checked(str(p), warn=False)
    assert len(d[(1, 2)]) == 1
    assert [s["entry"] for s in skipped] == [0, 1, 3, 4, 5]
    assert "missing field" in skipped[0]["reason"] and "not finite" in skipped[1]["reason"]
    assert "non-positive" in skipped[2]["reason"] and "4 numbers" in skipped[4]["reason"]
    p.write_text(json.dumps("not detections"))
    with pytest.raises(ValueError, match="d.json"):
        detections.load_detections(str(p))


@pytest.mark.slow
def test_network_path_end_to_end(tmp_path):
    """Train a tiny network a few steps, then predict.load + evaluate write every output."""
    from tests.test_train import _cfg

    extra = ["num_steps=4", "checkpoint_every=2", "log_every=2", "synthetic.test_images=3",
             "test_split=test"]
    cfg = _cfg(tmp_path / "data", extra)
    train.train_and_evaluate(cfg, str(tmp_path / "run"), progress=False)
    pred = predict.load(str(tmp_path / "run" / "obj_000001"))
    assert pred.bits == 8 and pred.input_size == 32
    rois = np.zeros((2, 32, 32, 3), np.uint8)
    mask, codes = pred.raw_outputs(rois)
    assert mask.shape == (2, 16, 16) and codes.shape == (2, 16, 16, 8)
    res = report.run(cfg, str(tmp_path / "run"), progress=False)
    v = res["objects"]["1"]
    _check_against_files(tmp_path / "data", tmp_path / "run" / "eval_test", res)
    assert v["per_bit_error"] is not None and len(v["per_bit_error"]) == 8
    assert 0 <= v["mask_iou"] <= 1 and res["mean"]["mask_iou"] == v["mask_iou"]
    out = tmp_path / "run" / "eval_test"
    assert (out / "results.json").is_file() and (out / "results.csv").is_file()
    assert (out / "pictures" / "per_bit_error.png").is_file()
    times = {}
    for line in (out / f"zebrajax_{cfg.dataset}-test.csv").read_text().splitlines()[1:]:
        scene, im, *_, time = line.split(",")
        times.setdefault((scene, im), set()).add(time)
    assert all(len(v) == 1 for v in times.values())  # one time per image (the BOP toolkit's rule)
    # The same test images as 16-bit grayscale PNGs (T-LESS / ITODD-like): every stage works.
    import cv2

    for jpg in (tmp_path / "data" / "test").rglob("rgb/*.jpg"):
        gray16 = cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
        cv2.imwrite(str(jpg.with_suffix(".png")), gray16)
    res16 = report.run(cfg, str(tmp_path / "run"), out_dir=str(tmp_path / "eval16"),
                       progress=False)
    assert res16["mean"]["instances"] == res["mean"]["instances"]
    assert (tmp_path / "eval16" / "results.json").is_file()
    assert list((out / "pictures").glob("*_bits.png"))
    # A learning curve's point: evaluate --checkpoint STEP scores that step's network.
    assert res["objects"]["1"]["checkpoint"]["step"] == 4
    from tests.test_train import TINY
    rc = evaluate.main([str(ROOT / "experiments" / "ycbv.py"), *TINY,
                        f"dataset_root={tmp_path / 'data'}", *extra, "--workdir",
                        str(tmp_path / "run"), "--checkpoint", "2", "--out",
                        str(tmp_path / "eval2"), "--no-labels"])
    assert rc == 0
    got = json.loads((tmp_path / "eval2" / "results.json").read_text())
    assert got["objects"]["1"]["checkpoint"] == {"which": "step", "step": 2}
    assert "| step 2 |" in report.format_table(got)
    with pytest.raises(FileNotFoundError, match=r"no checkpoint of step 3; it keeps steps \[2, 4\]"):
        report.run(cfg, str(tmp_path / "run"), checkpoint=3, progress=False, labels=False,
                   out_dir=str(tmp_path / "eval3"))


def _check_against_files(root, out, res):
    """The result of obj 1 recomputed from the files alone: the instances above visib_fract 0.1
    counted in scene_gt_info.json, each CSV pose's ADD to every instance of its image by brute
    force, and the recall by the toolkit's rule written out again here: by score, each estimate
    to the unmatched instance of lowest ADD below 0.1 d."""
    from zebrajax.formats import bop
    from zebrajax.surface import meshes

    gts = {}
    for sdir in sorted(p for p in (root / "test").iterdir() if p.is_dir()):
        scene_gt = bop.load_scene_gt(sdir / "scene_gt.json")
        info = bop.load_scene_gt_info(sdir / "scene_gt_info.json")
        for im, lst in scene_gt.items():
            for g_id, g in enumerate(lst):
                if g.obj_id == 1 and info[im][g_id].visib_fract >= 0.1:
                    gts.setdefault((int(sdir.name), im), {})[g_id] = g
    n = sum(len(x) for x in gts.values())
    v = res["objects"]["1"]
    assert v["instances"] == n == res["mean"]["bop19"]["targets"] > 0
    assert res["mean"]["bop19"]["pooling"] == "instances"
    pts = meshes.load_mesh(bop.model_path(root / "models", 1)).vertices
    d = bop.load_models_info(root / "models" / "models_info.json")[1].diameter
    (csv,) = out.glob("zebrajax_*-test.csv")
    rows = [r for r in results.read_bop_csv(csv) if r["obj_id"] == 1]
    hits = 0
    for key, inst in gts.items():
        matched = set()
        for r in sorted([r for r in rows if (r["scene_id"], r["im_id"]) == key],
                        key=lambda r: -r["score"]):
            err = {g_id: np.linalg.norm((pts @ r["R"].T + r["t"]) - (pts @ g.R.T + g.t),
                                        axis=1).mean() for g_id, g in inst.items()
                   if g_id not in matched}
            ok = {g_id: e for g_id, e in err.items() if e < 0.1 * d}
            if ok:
                matched.add(min(ok, key=ok.get))
        hits += len(matched)
    assert abs(v["add_s_recall"] - hits / n) < 1e-12
    inst_rows = json.loads((out / "instances_obj000001.json").read_text())
    assert sum(r["ok"] for r in inst_rows) == len(rows) <= n


def test_pred_codes_decodes_bits_and_radix_digits():

    rng = np.random.default_rng(0)
    codes = rng.integers(0, 256, size=(5, 7)).astype(np.uint32)
    # radix 2: logit > 0 <=> bit set, MSB first (by hand: bit j of code c is (c >> (7 - j)) & 1).
    bits = np.stack([(codes >> (7 - j)) & 1 for j in range(8)], -1)
    logits = np.where(bits == 1, 1.0, -1.0) * rng.uniform(0.1, 3, bits.shape)
    np.testing.assert_array_equal(codes_lib.logits_to_codes(logits, 2), codes)
    # radix 4: 4 digits of 2 bits, the largest of the 4 logits per digit wins.
    digits = np.stack([(codes >> (6 - 2 * j)) & 3 for j in range(4)], -1)
    logits4 = rng.normal(size=digits.shape + (4,))
    np.put_along_axis(logits4, digits[..., None].astype(np.int64), 10.0, axis=-1)
    np.testing.assert_array_equal(codes_lib.logits_to_codes(logits4, 4), codes)


def test_roi_errors_mask_iou_and_bit_errors_in_closed_form():
    """An 8x8 ROI cropped with the identity: the ground truth visible in rows 0-3 (code 5 =
    0b0101), the network's mask over rows 2-7 predicting code 4 (0b0100) everywhere.
    Intersection 2 rows, union 8 rows: IoU 16 / 64; inside the ground truth (32 pixels) only the
    last of the 4 bits is wrong."""
    gt_map = np.full((8, 8), -1, np.int32)
    gt_map[:4] = 5
    mask_logits = np.where(np.arange(8)[:, None] >= 2, 3.0, -3.0) * np.ones((1, 8, 8))
    bits4 = np.array([0, 1, 0, 0], float) * 2 - 1  # code 4, MSB first, as +-1 logits
    code_logits = np.broadcast_to(bits4, (1, 8, 8, 4)).copy()
    identity = np.array([[[1.0, 0, 0], [0, 1.0, 0]]], np.float32)
    (e,) = list(scoring.roi_errors((mask_logits, code_logits, identity), gt_map, 4, 2))
    assert (e.mask_inter, e.mask_union) == (16, 64)
    assert e.pixels == 32
    np.testing.assert_array_equal(e.wrong_bits, [0, 0, 0, 32])
    assert (e.pred[:2] == -1).all() and (e.pred[2:] == 4).all()
    np.testing.assert_array_equal(e.gt, gt_map)


def test_an_evaluation_folder_of_another_dataset_is_refused(tmp_path):
    """The recipes evaluate one workdir on real photos and on synthetic scenes, both test
    splits: the second must not overwrite the first's results in the shared default folder, nor
    take its ground-truth labels (keyed by scene and image ids) for its own."""
    out = tmp_path / "run" / "eval_test"
    out.mkdir(parents=True)
    real, synth = tmp_path / "BOP" / "lmo", tmp_path / "lmo_real_data"
    report.claim_out_dir(str(out), str(real), "test", str(tmp_path / "dets.json"))
    assert json.loads((out / report.SOURCE).read_text()) == {
        "dataset_root": str(real.resolve()), "split": "test",
        "detections": str((tmp_path / "dets.json").resolve())}
    report.claim_out_dir(str(out), str(real), "test", str(tmp_path / "dets.json"))  # again: fine
    (out / "results.json").write_text('{"mean": "the real photos\' results"}')
    for other in ((synth, "test", None), (real, "test", None), (real, "val", str(tmp_path / "d"))):
        with pytest.raises(FileExistsError, match=r"eval_test holds the evaluation of .*--out"):
            report.claim_out_dir(str(out), str(other[0]), other[1], other[2])
    # through evaluate's job, before anything is read or written
    cfg = config.load(str(ROOT / "experiments" / "quickstart.py"), [f"dataset_root={synth}"])
    with pytest.raises(FileExistsError, match=re.escape(str(synth.resolve()))):
        report.run(cfg, str(tmp_path / "run"), progress=False)
    assert (out / "results.json").read_text() == '{"mean": "the real photos\' results"}'
    assert sorted(p.name for p in out.iterdir()) == ["results.json", report.SOURCE]
    assert evaluate.main([str(ROOT / "experiments" / "quickstart.py"), "--workdir", str(tmp_path / "run"),
                          f"dataset_root={synth}"]) != 0

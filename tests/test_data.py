"""data: the sample index, the BOP source, mixed deterministic batches, resumable iterators."""

import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from zebrajax.data import crops
from zebrajax.data import pipeline as data
from zebrajax.data import transforms
from zebrajax.formats import bop
from tests.helpers import synthetic_dataset
from tests.test_synthesize import CFG


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """6 images (2 scenes of 3) of the demo objects 1-3 at 320x240, with code maps."""
    return synthetic_dataset(tmp_path_factory.mktemp("data_ds"), 6, seed=11)


def _brute_force(root, split, obj_id, thr):
    """(scene, im, gt) of every instance of obj_id with visib_fract > thr, from the raw JSON."""
    out = []
    for sdir in sorted((root / split).iterdir()):
        if not sdir.is_dir() or not sdir.name.isdigit():
            continue
        gt = json.loads((sdir / "scene_gt.json").read_text())
        info = json.loads((sdir / "scene_gt_info.json").read_text())
        for im in sorted(gt, key=int):
            for g, (a, b) in enumerate(zip(gt[im], info[im])):
                if a["obj_id"] == obj_id and b["visib_fract"] > thr:
                    out.append((int(sdir.name), int(im), g))
    return out


def _rows(ix):
    return list(zip(ix.scene_id.tolist(), ix.im_id.tolist(), ix.gt_id.tolist()))


# --------------------------------------------------------------------------------------------
# Index.
# --------------------------------------------------------------------------------------------


def test_index_matches_a_brute_force_count(dataset):
    fracs = sorted({x["visib_fract"] for p in (dataset / "train_pbr").glob("*/scene_gt_info.json")
                    for v in json.loads(p.read_text()).values() for x in v})
    for obj_id in (1, 2, 3):
        for thr in (0.0, 0.2, fracs[len(fracs) // 2]):  # the last one: an exact visib_fract
            ix = data.index_split(dataset, "train_pbr", obj_id, thr)
            assert _rows(ix) == _brute_force(dataset, "train_pbr", obj_id, thr)
            assert np.all(ix.visib_fract > thr)
    ix = data.index_split(dataset, "train_pbr", 2, 0.0)
    assert ix.codes_dir == str(dataset / "train_pbr_codes") and ix.obj_id == 2
    assert ix.R.shape == (len(ix), 3, 3) and ix.t.shape == (len(ix), 3)
    assert ix.K.shape == (len(ix), 3, 3) and ix.bbox_visib.shape == (len(ix), 4)
    np.testing.assert_allclose(ix.K[0], np.reshape(CFG.K, (3, 3)))
    s, i, g = _rows(ix)[0]
    sdir = bop.scene_dir(dataset, "train_pbr", s)
    gt = bop.load_scene_gt(f"{sdir}/scene_gt.json")[i][g]
    np.testing.assert_array_equal(ix.R[0], gt.R)
    np.testing.assert_array_equal(ix.t[0], gt.t)
    info = bop.load_scene_gt_info(f"{sdir}/scene_gt_info.json")[i][g]
    np.testing.assert_array_equal(ix.bbox_visib[0], info.bbox_visib)


def test_index_errors(dataset, tmp_path):
    with pytest.raises(ValueError, match=r"train_pbr.*obj_id 99.*visib_fract > 0.2"):
        data.index_split(dataset, "train_pbr", 99, 0.2)
    with pytest.raises(ValueError, match="visib_fract > 1.0"):
        data.index_split(dataset, "train_pbr", 1, 1.0)  # strict: fully visible is not > 1
    with pytest.raises(FileNotFoundError, match="nosuch"):
        data.index_split(dataset, "nosuch", 1, 0.2)
    broken = tmp_path / "broken"
    shutil.copytree(dataset / "train_pbr" / "000000", broken / "train_pbr" / "000000",
                    ignore=shutil.ignore_patterns("rgb", "depth", "mask*"))
    (broken / "train_pbr" / "000000" / "scene_gt_info.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"000000/scene_gt_info.json"):
        data.index_split(broken, "train_pbr", 1, 0.2)
    (broken / "train_pbr" / "000000" / "scene_gt_info.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"scene_gt_info.json: malformed JSON"):
        data.index_split(broken, "train_pbr", 1, 0.2)
    info = json.loads((dataset / "train_pbr" / "000000" / "scene_gt_info.json").read_text())
    info["0"] = info["0"][:-1]
    (broken / "train_pbr" / "000000" / "scene_gt_info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"scene_gt_info.json: image 0 has"):
        data.index_split(broken, "train_pbr", 1, 0.0)


# --------------------------------------------------------------------------------------------
# Source.
# --------------------------------------------------------------------------------------------


def test_source_elements(dataset):
    src = data.BopSource(data.index_split(dataset, "train_pbr", 1, 0.0))
    src = pickle.loads(pickle.dumps(src))
    e = src[len(src) - 1]
    assert e["image"].shape == (240, 320, 3) and e["image"].dtype == np.uint8
    assert e["mask_visib"].dtype == e["mask"].dtype == bool
    assert e["code_map"].dtype == np.int32 and e["code_map"].shape == (240, 320)
    assert not (e["mask_visib"] & ~e["mask"]).any()
    # Inside the visible mask the (amodal) code map has codes (edge pixels may round apart).
    assert (e["code_map"][e["mask_visib"]] >= 0).mean() > 0.97
    assert e["obj_id"] == 1 and e["index"] == len(src) - 1
    s, i = e["scene_id"], e["im_id"]
    sdir = bop.scene_dir(dataset, "train_pbr", s)
    np.testing.assert_array_equal(e["image"], bop.load_image(bop.image_path(sdir, i)))
    np.testing.assert_array_equal(src[-1]["image"], e["image"])
    with pytest.raises(IndexError):
        src[len(src)]
    ev = data.BopSource(src.index, with_codes=False, with_masks=False)[0]
    assert "code_map" not in ev and "mask" not in ev and "mask_visib" not in ev


def test_source_errors_name_the_files(dataset, tmp_path):
    ix = data.index_split(dataset, "train_pbr", 1, 0.0)
    with pytest.raises(FileNotFoundError, match="render_labels"):
        data.BopSource(data.index_split(dataset, "train_pbr", 1, 0.0, codes_dir=tmp_path / "none"))
    shutil.copytree(ix.codes_dir, tmp_path / "codes")
    victim = data.code_map_path(str(tmp_path / "codes"), int(ix.scene_id[0]), int(ix.im_id[0]),
                                int(ix.gt_id[0]))
    os.remove(victim)
    src = data.BopSource(data.index_split(dataset, "train_pbr", 1, 0.0,
                                          codes_dir=tmp_path / "codes"))
    with pytest.raises(FileNotFoundError, match=r"(?s)" + re.escape(victim) + ".*render_labels"):
        src[0]


def test_gray_images_are_stacked(dataset, tmp_path):
    root = tmp_path / "gray"
    shutil.copytree(dataset / "train_pbr" / "000000", root / "train_pbr" / "000000")
    ix = data.index_split(root, "train_pbr", 1, 0.0, codes_dir=dataset / "train_pbr_codes")
    sdir = bop.scene_dir(root, "train_pbr", int(ix.scene_id[0]))
    p = bop.image_path(sdir, int(ix.im_id[0]))
    gray = cv2.cvtColor(cv2.imread(p), cv2.COLOR_BGR2GRAY)
    cv2.imwrite(p, gray)
    img = data.BopSource(ix)[0]["image"]
    assert img.shape == (240, 320, 3)
    assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2])


# --------------------------------------------------------------------------------------------
# A training sample: crop, masks and codes agree with the full image.
# --------------------------------------------------------------------------------------------


def _bilinear(img, x, y):
    """Independent bilinear sample of (H, W, C) float at float (x, y), zero outside."""
    h, w = img.shape[:2]
    pad = np.zeros((h + 2, w + 2, img.shape[2]))
    pad[1:-1, 1:-1] = img
    x, y = np.clip(x + 1, 0, w + 1 - 1e-9), np.clip(y + 1, 0, h + 1 - 1e-9)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w + 1), np.minimum(y0 + 1, h + 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * pad[y0, x0] + fx * (1 - fy) * pad[y0, x1]
            + (1 - fx) * fy * pad[y1, x0] + fx * fy * pad[y1, x1])


def test_zoom_range_is_configurable(dataset):
    raw = data.BopSource(data.index_split(dataset, "train_pbr", 2, 0.3))[0]
    plain = transforms.TrainTransform.from_defaults(augment_color=False, zoom_in=False, padding=1.1)
    fixed = transforms.TrainTransform.from_defaults(augment_color=False, padding=1.1, zoom_scale=(1.0, 1.0), zoom_shift=0.0)
    a = plain.random_map(raw, np.random.default_rng(0))
    b = fixed.random_map(raw, np.random.default_rng(0))  # a degenerate zoom is the plain crop
    np.testing.assert_array_equal(a["crop"], b["crop"])
    np.testing.assert_array_equal(a["image"], b["image"])
    narrow = transforms.TrainTransform.from_defaults(augment_color=False, padding=1.1, zoom_scale=(0.9, 1.15), zoom_shift=0.1)
    x, y, w, h = raw["bbox_visib"]
    for k in range(20):
        cx, cy, bw, bh = narrow_box = crops.zoom_in_box(raw["bbox_visib"], np.random.default_rng(k),
                                                    narrow.zoom_scale, narrow.zoom_shift, 1.1)
        assert 0.9 * 1.1 * w - 1e-9 <= bw <= 1.15 * 1.1 * w + 1e-9, narrow_box
        assert abs(cx - (x + w / 2)) <= 0.1 * w + 1e-9 and abs(cy - (y + h / 2)) <= 0.1 * h + 1e-9
        # random_map draws that very box from the same generator (colour augmentation off).
        s = narrow.random_map(raw, np.random.default_rng(k))
        want = crops.crop_affines(narrow_box, narrow.input_size, narrow.method, (320, 240))[1]
        np.testing.assert_allclose(s["crop"], want, rtol=1e-6, atol=1e-4)
    with pytest.raises(ValueError, match="zoom_scale"):
        transforms.TrainTransform.from_defaults(zoom_scale=(1.2, 1.0))


@pytest.mark.parametrize("method", crops.CROP_METHODS)
def test_training_sample_is_consistent_with_the_full_image(dataset, method):
    src = data.BopSource(data.index_split(dataset, "train_pbr", 2, 0.3))
    tr = transforms.TrainTransform.from_defaults(method=method, augment_color=False)
    n_checked = 0
    for k in range(min(len(src), 4)):
        raw = src[k]
        s = tr.random_map(raw, np.random.default_rng([5, k]))
        codes, mask, full = s["codes"], s["mask"].astype(bool), s["full_mask"].astype(bool)
        assert (codes[mask] >= 0).mean() > 0.97  # the visible object has codes
        assert not (mask & ~full).any()
        # Map every code pixel back: it lands on a full-image pixel with the same code.
        back = crops.invert_affine(s["crop"].astype(np.float64))
        i, j = np.nonzero(codes >= 0)
        xy = crops.apply_affine(back, np.stack([j, i], -1).astype(np.float64))
        xn = np.clip(np.floor(xy[:, 0] + 0.5).astype(int), 0, 319)
        yn = np.clip(np.floor(xy[:, 1] + 0.5).astype(int), 0, 239)
        assert np.mean(raw["code_map"][yn, xn] == codes[i, j]) > 0.99
        i, j = np.nonzero(mask)
        xy = crops.apply_affine(back, np.stack([j, i], -1).astype(np.float64))
        xn, yn = np.floor(xy[:, 0] + 0.5).astype(int), np.floor(xy[:, 1] + 0.5).astype(int)
        assert np.mean(raw["mask_visib"][yn, xn]) > 0.99
        # The 256 image is the same window: its pixel (u, v) sees 2 (u_out + 0.5) - 0.5.
        a_in = crops.compose_affine(crops.scale_affine(2), s["crop"].astype(np.float64))
        uv = np.random.default_rng(k).integers(0, 256, (300, 2))
        xy = crops.apply_affine(crops.invert_affine(a_in), uv.astype(np.float64))
        want = _bilinear(raw["image"].astype(np.float64), xy[:, 0], xy[:, 1])
        got = s["image"][uv[:, 1], uv[:, 0]].astype(np.float64)
        assert np.abs(got - want).max() <= 2.0
        np.testing.assert_allclose(s["K"], raw["K"], rtol=1e-6)
        np.testing.assert_allclose(s["t"], raw["t"], rtol=1e-6)
        n_checked += 1
    assert n_checked >= 2


# --------------------------------------------------------------------------------------------
# Mixed batches and iterators.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sources(dataset):
    return [data.BopSource(data.index_split(dataset, "train_pbr", o, 0.0)) for o in (1, 3)]


def _equal(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_rows_cover_each_epoch_once(sources):
    sampler = data.MixedBatchSampler(sources, [2, 3], transforms.TrainTransform.from_defaults(), seed=4)
    n0, n1 = len(sources[0]), len(sources[1])
    rows = [sampler.rows(k) for k in range(3 * max(n0, n1))]
    assert all([s for s, _ in r] == [0, 0, 1, 1, 1] for r in rows)
    seq0 = [i for r in rows for s, i in r if s == 0]
    seq1 = [i for r in rows for s, i in r if s == 1]
    for seq, n in ((seq0, n0), (seq1, n1)):
        epochs = [seq[e * n:(e + 1) * n] for e in range(len(seq) // n)]
        assert len(epochs) >= 2
        assert all(sorted(ep) == list(range(n)) for ep in epochs)  # every sample once an epoch
        assert epochs[0] != epochs[1] or n < 3  # reshuffled per epoch
    other = data.MixedBatchSampler(sources, [2, 3], transforms.TrainTransform.from_defaults(), seed=5)
    assert [other.rows(k) for k in range(len(rows))] != rows
    with pytest.raises(ValueError, match="one batch size per source"):
        data.MixedBatchSampler(sources, [2], transforms.TrainTransform.from_defaults(), seed=0)
    with pytest.raises(ValueError, match="seed"):
        data.MixedBatchSampler(sources, [2, 3], transforms.TrainTransform.from_defaults(), seed=-1)


def test_batches_mix_sources_in_order_and_depend_only_on_seed(sources):
    tr = transforms.TrainTransform.from_defaults()
    ds = data.make_train_dataset(sources, [2, 3], tr, seed=7)
    assert len(ds) >= 2**40
    b = ds[5]
    assert b["image"].shape == (5, 256, 256, 3) and b["codes"].shape == (5, 128, 128)
    np.testing.assert_array_equal(b["obj_id"], [1, 1, 3, 3, 3])
    sampler = data.MixedBatchSampler(sources, [2, 3], tr, seed=7)
    for r, (s, i) in enumerate(sampler.rows(5)):
        ix = sources[s].index
        assert (b["scene_id"][r], b["im_id"][r], b["gt_id"][r], b["index"][r]) == (
            ix.scene_id[i], ix.im_id[i], ix.gt_id[i], i)
    assert _equal(b, data.make_train_dataset(sources, [2, 3], tr, seed=7)[5])  # pure in (seed, k)
    assert _equal(ds[2**40 + 3], ds[2**40 + 3])
    c = data.make_train_dataset(sources, [2, 3], tr, seed=8)[5]
    assert not np.array_equal(b["image"], c["image"])


def test_iterator_state_round_trip_in_process(sources):
    ds = data.make_train_dataset(sources, [1, 2], transforms.TrainTransform.from_defaults(), seed=3)
    it = data.make_train_iterator(ds, num_workers=0)
    first = [next(it) for _ in range(3)]
    state = json.loads(json.dumps(it.get_state()))
    more = [next(it) for _ in range(2)]
    fresh = data.make_train_iterator(ds, num_workers=0)
    fresh.set_state(state)
    assert all(_equal(a, b) for a, b in zip(more, [next(fresh) for _ in range(2)]))
    assert all(_equal(a, ds[k]) for k, a in enumerate(first + more))


@pytest.mark.slow
def test_iterator_with_workers_equals_in_process_and_resumes(sources):
    ds = data.make_train_dataset(sources, [1, 2], transforms.TrainTransform.from_defaults(), seed=3)
    expect = [ds[k] for k in range(5)]
    it = data.make_train_iterator(ds, num_workers=2)
    first = [next(it) for _ in range(3)]
    state = json.loads(json.dumps(it.get_state()))
    more = [next(it) for _ in range(2)]
    assert all(_equal(a, b) for a, b in zip(first + more, expect))
    fresh = data.make_train_iterator(ds, num_workers=2)
    fresh.set_state(state)
    assert all(_equal(a, b) for a, b in zip([next(fresh) for _ in range(2)], expect[3:]))


def test_cached_source_gives_the_same_batches(sources):
    cached = [data.CachedSource(s, max_mb=64) for s in sources]
    assert len(cached[0]) == len(sources[0])
    e, c = sources[0][1], cached[0][1]
    assert _equal(e, c) and cached[0]._cache  # now held
    assert _equal(e, cached[0][1 - len(sources[0])])  # a hit, negative index
    assert not cached[0][1]["image"].flags.writeable  # a transform cannot write into the cache
    with pytest.raises(ValueError, match="read-only"):
        cached[0][1]["image"][0, 0] = 0
    with pytest.raises(IndexError):
        cached[0][len(sources[0])]
    # Colour augmentation and zoom-in on, several epochs of each source: batches equal the
    # uncached ones, in process and through a worker (which starts with an empty cache).
    tr = transforms.TrainTransform.from_defaults()
    ref = data.make_train_dataset(sources, [1, 2], tr, seed=3)
    ds = data.make_train_dataset(cached, [1, 2], tr, seed=3)
    n = 3 * max(len(s) for s in sources)
    assert all(_equal(ref[k], ds[k]) for k in range(n))
    assert all(len(c._cache) == len(s) for c, s in zip(cached, sources))
    clone = pickle.loads(pickle.dumps(cached[0]))
    assert clone._cache == {} and _equal(clone[0], sources[0][0])
    it = data.make_train_iterator(data.make_train_dataset(cached, [1, 2], tr, seed=3),
                                  num_workers=1)
    assert all(_equal(next(it), ref[k]) for k in range(4))
    # The cap: a sample is ~0.7 MB here; 1 MB holds one, and the rest are decoded each time.
    small = data.CachedSource(sources[0], max_mb=1.0)
    assert all(_equal(small[k], sources[0][k]) for k in range(len(sources[0])))
    assert len(small._cache) == 1 and small._bytes <= small.max_bytes
    with pytest.raises(ValueError, match="max_mb"):
        data.CachedSource(sources[0], max_mb=0)


# --------------------------------------------------------------------------------------------
# Evaluation data, and the real LM-O test subset (no labels there).
# --------------------------------------------------------------------------------------------


def test_eval_dataset_in_index_order(sources):
    ev = data.make_eval_dataset(sources[0], transforms.EvalTransform.from_defaults())
    assert len(ev) == len(sources[0])
    for k in range(min(3, len(ev))):
        e = ev[k]
        assert e["index"] == k and e["codes"].shape == (128, 128)
        np.testing.assert_allclose(e["bbox"], crops.pad_box(sources[0].index.bbox_visib[k]), rtol=1e-6)


def test_real_lmo_test_split(lmo_root):
    ix = data.index_split(lmo_root, "test", 1, 0.1)
    assert _rows(ix) == _brute_force(lmo_root, "test", 1, 0.1)
    for obj_id in (5, 8):
        assert len(data.index_split(lmo_root, "test", obj_id, 0.1)) == len(
            _brute_force(lmo_root, "test", obj_id, 0.1))
    with pytest.raises(FileNotFoundError, match="render_labels"):
        data.BopSource(ix)  # no code maps in the shared subset
    src = data.BopSource(ix, with_codes=False, with_masks=False)
    ev = data.make_eval_dataset(src, transforms.EvalTransform.from_defaults())
    cam = bop.load_camera(lmo_root / "camera.json")
    for k in range(min(2, len(ev))):
        e = ev[k]
        assert e["image"].shape == (256, 256, 3) and e["obj_id"] == 1
        np.testing.assert_allclose(e["K"], cam["K"], rtol=1e-5)
        # The GT box centre lands in the crop centre, and the crop is not empty.
        centre = crops.apply_affine(e["crop"], e["bbox"][:2])
        np.testing.assert_allclose(centre, [63.5, 63.5], atol=1e-3)
        assert e["image"].std() > 5


_ORPHAN_SCRIPT = """
import sys
import grain
import numpy as np
from zebrajax.data import pipeline
it = pipeline.make_train_iterator(grain.MapDataset.range(10**9).map(np.sqrt), num_workers=2)
next(it)
print("ready", flush=True)
sys.stdin.read()  # until killed
"""


def _children(pid: int) -> list[int]:
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(name))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc (Linux) to find the workers")
def test_loader_workers_exit_when_the_training_process_is_killed():
    # SIGKILL gives grain no chance to stop its workers; they must notice and exit themselves.
    proc = subprocess.Popen([sys.executable, "-c", _ORPHAN_SCRIPT], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        workers = _children(proc.pid)
        assert len(workers) >= 2, workers
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [w for w in workers if _alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)  # do not leave them spinning after a failure
    assert not left, f"loader workers {left} outlived the killed training process"

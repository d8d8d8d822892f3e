"""data.records: instance windows decoded once, read back by memory map, equal to the decoded path."""

import json
import os

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zebrajax import config
from zebrajax.data import augment, crops, records, transforms
from zebrajax.data import pipeline as data
from zebrajax.training import loop
from tests.helpers import synthetic_dataset

REACH = records.Reach(scale=1.25 * 1.5, shift=0.25)  # the default zoom-in and padding


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """6 images (2 scenes of 3) of the demo objects 1-3 at 320x240, with 10-bit code maps."""
    return synthetic_dataset(tmp_path_factory.mktemp("records_ds"), 6, seed=11)


@pytest.fixture(scope="module")
def pair(dataset):
    """(decoding source, record source) of object 2."""
    ix = data.index_split(dataset, "train_pbr", 2, 0.0)
    return data.BopSource(ix), records.source(ix, REACH, code_bits=10, progress=False)


# --------------------------------------------------------------------------------------------
# Windows.
# --------------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.floats(0, 600), st.floats(0, 440), st.floats(0, 300), st.floats(0, 300),
       st.sampled_from(crops.CROP_METHODS), st.integers(0, 2**31 - 1))
def test_window_holds_every_pixel_a_crop_reads(x, y, w, h, method, seed):
    """Every image pixel a zoomed crop samples bilinearly, and the blurs' 4 px around it, lies in
    the window (brute force: the output pixels' source points, mapped back)."""
    W, H = 640, 480
    x0, y0, ww, wh = records.window((x, y, w, h), (W, H), REACH)
    assert 0 <= x0 and 0 <= y0 and x0 + ww <= W and y0 + wh <= H
    rng = np.random.default_rng(seed)
    g = np.arange(64, dtype=np.float64)
    uv = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    for _ in range(20):
        box = crops.zoom_in_box((x, y, w, h), rng, (0.75, 1.25), 0.25, padding=1.5)
        try:
            A = crops.crop_affine(box, 64, method, (W, H))
        except ValueError:  # crop_resize of a box outside the image: no crop at all
            continue
        xy = crops.apply_affine(crops.invert_affine(A), uv)
        inside = (xy[:, 0] > -1) & (xy[:, 0] < W) & (xy[:, 1] > -1) & (xy[:, 1] < H)
        xy = xy[inside]
        if not len(xy):
            continue
        lo = np.maximum(np.floor(xy.min(0)) - 4, 0)
        hi = np.minimum(np.floor(xy.max(0)) + 1 + 4, [W - 1, H - 1])
        assert lo[0] >= x0 and lo[1] >= y0, (box, lo, (x0, y0))
        assert hi[0] <= x0 + ww - 1 and hi[1] <= y0 + wh - 1, (box, hi, (x0, y0, ww, wh))


# --------------------------------------------------------------------------------------------
# Samples equal the decoded path.
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_record_elements_are_the_decoded_elements_cut_to_the_window(pair):
    src, rec = pair
    assert len(rec) == len(src) >= 3
    for i in range(len(src)):
        a, b = src[i], rec[i]
        x0, y0 = b["origin"]
        h, w = b["image"].shape[:2]
        assert tuple(b["image_size"]) == (a["image"].shape[1], a["image"].shape[0])
        for key in ("image", "mask_visib", "mask", "code_map"):
            np.testing.assert_array_equal(b[key], a[key][y0:y0 + h, x0:x0 + w], err_msg=key)
            assert b[key].dtype == a[key].dtype, key
        # Nothing of the object lies outside its window.
        assert a["mask"].sum() == b["mask"].sum() and (a["code_map"] >= 0).sum() == (
            b["code_map"] >= 0).sum()
        for key in ("K", "R", "t", "bbox_visib", "obj_id", "scene_id", "im_id", "gt_id"):
            np.testing.assert_array_equal(b[key], a[key])


@pytest.mark.parametrize("method", crops.CROP_METHODS)
def test_training_samples_equal_for_the_same_draw(pair, method):
    """Without colour augmentation a sample is the same function of the rng on both paths: the
    same crop box and affine, the same labels, the image to the warp's fixed-point rounding."""
    src, rec = pair
    tr = transforms.TrainTransform.from_defaults(input_size=128, method=method,
                                                 augment_color=False)
    ev = transforms.EvalTransform.from_defaults(input_size=128, method=method)
    for i in range(len(src)):
        for seed in range(6):
            a = tr.random_map(src[i], np.random.default_rng([seed, i]))
            b = tr.random_map(rec[i], np.random.default_rng([seed, i]))
            for s, t in ((a, b), (ev.map(src[i]), ev.map(rec[i]))):
                np.testing.assert_array_equal(s["crop"], t["crop"])
                np.testing.assert_array_equal(s["bbox"], t["bbox"])
                for key in ("mask", "full_mask", "codes"):
                    assert np.mean(s[key] == t[key]) >= 0.999, key
                assert np.abs(s["image"].astype(int) - t["image"]).max() <= 1


def test_windowed_pointwise_and_blur_ops_equal_the_full_image_cut(pair):
    """Ops that read a pixel's own value (or the blurs, away from the window's edge) give the
    full image's result cut to the window, for the same draws."""
    src, rec = pair
    full, win = src[0]["image"], rec[0]["image"]
    x0, y0 = rec[0]["origin"]
    h, w = win.shape[:2]
    cut = np.s_[y0:y0 + h, x0:x0 + w]
    inner = np.s_[4:-4, 4:-4]
    ops = [lambda im, r: augment.add(im, r), lambda im, r: augment.invert(im, r, 0.5),
           lambda im, r: augment.multiply(im, r, per_channel=0.8),
           lambda im, r: augment.linear_contrast(im, r)]
    blurs = [lambda im, r: augment.motion_blur(im, r, 5), lambda im, r: augment.gaussian_blur(im, r)]
    for seed in range(10):
        for op in ops:
            np.testing.assert_array_equal(op(win, np.random.default_rng(seed)),
                                          op(full, np.random.default_rng(seed))[cut])
        for op in blurs:
            got = op(win, np.random.default_rng(seed))
            want = op(full, np.random.default_rng(seed))[cut]
            np.testing.assert_array_equal(got[inner], want[inner])


@pytest.mark.parametrize("W,H", [(640, 480), (333, 250), (61, 47)])
def test_dropout_grid_of_a_window_is_the_full_images(W, H):
    """A full-size frame draws the same cells as the plain op (same seed: the same mask); a
    window's mask is constant on the full image's cells, as OpenCV's nearest upscaling lays them
    out (an index grid resized by cv2), and drops p of its pixels."""
    for seed in range(5):
        np.testing.assert_array_equal(
            augment.coarse_dropout_mask((H, W), np.random.default_rng(seed), 0.3),
            augment.coarse_dropout_mask((H, W), np.random.default_rng(seed), 0.3,
                                        frame=(0, 0, W, H)))
    hs, ws = max(int(H * 0.05), 3), max(int(W * 0.05), 3)
    cell_id = cv2.resize(np.arange(hs * ws, dtype=np.float32).reshape(hs, ws), (W, H),
                         interpolation=cv2.INTER_NEAREST).astype(int)
    rng = np.random.default_rng(0)
    fracs = []
    for _ in range(200):
        x0, y0 = int(rng.integers(0, W - 5)), int(rng.integers(0, H - 5))
        w, h = int(rng.integers(5, W - x0 + 1)), int(rng.integers(5, H - y0 + 1))
        m = augment.coarse_dropout_mask((h, w), rng, 0.3, frame=(x0, y0, W, H))
        ids = cell_id[y0:y0 + h, x0:x0 + w]
        for c in np.unique(ids):
            assert len(np.unique(m[ids == c])) == 1
        fracs.append(m.mean())
    assert abs(np.mean(fracs) - 0.3) < 4 * np.std(fracs) / np.sqrt(len(fracs))


def test_colour_augmentation_of_a_window_is_distributed_as_the_full_images(pair):
    """Over 400 seeds the windowed augmentation (crop pixels' mean and spread) matches the
    full-image augmentation cut to the window, within 4 standard errors."""
    src, rec = pair
    full, win = src[0]["image"], rec[0]["image"]
    x0, y0 = (int(v) for v in rec[0]["origin"])
    h, w = win.shape[:2]
    frame = (x0, y0, full.shape[1], full.shape[0])
    a, b = [], []
    for seed in range(400):
        fa = augment.color_augment(full, np.random.default_rng([1, seed]))[y0:y0 + h, x0:x0 + w]
        fb = augment.color_augment(win, np.random.default_rng([2, seed]), frame=frame)
        a.append((fa.mean(), fa.std(), (fa == 0).all(-1).mean()))
        b.append((fb.mean(), fb.std(), (fb == 0).all(-1).mean()))
    a, b = np.array(a), np.array(b)
    se = np.sqrt(a.var(0) / len(a) + b.var(0) / len(b))
    assert np.all(np.abs(a.mean(0) - b.mean(0)) < 4 * se + 1e-9), (a.mean(0), b.mean(0), se)


# --------------------------------------------------------------------------------------------
# The store: resumable, invalidated by its inputs, errors.
# --------------------------------------------------------------------------------------------


def _files(folder):
    return {n: open(os.path.join(folder, n), "rb").read() for n in
            ("windows.npy", "rgb.u8", "masks.u8", "codes.bin")}


def test_a_killed_build_resumes_to_the_same_store(dataset, tmp_path, monkeypatch):
    ix = data.index_split(dataset, "train_pbr", 1, 0.0)
    ix2 = data.index_split(dataset, "train_pbr", 1, 0.0,
                           codes_dir=str(tmp_path / "codes"))  # another store folder
    os.symlink(ix.codes_dir, ix2.codes_dir)
    ref = records.build(ix, REACH, 10, progress=False)
    monkeypatch.setattr(records, "_FLUSH_EVERY", 2)
    real_getitem = data.BopSource.__getitem__
    calls = []

    def dying(self, i):
        calls.append(i)
        if len(calls) == 4:
            raise KeyboardInterrupt  # a kill in the middle of instance 4
        return real_getitem(self, i)

    monkeypatch.setattr(data.BopSource, "__getitem__", dying)
    with pytest.raises(KeyboardInterrupt):
        records.build(ix2, REACH, 10, progress=False)
    folder = records.store_dir(ix2, records.fingerprint(ix2, REACH, 10))
    meta = json.load(open(os.path.join(folder, "meta.json")))
    assert meta["done"] == 2 and meta["n"] == len(ix2) > 3
    with pytest.raises(ValueError, match="2 of"):
        records.RecordSource(ix2, folder)
    monkeypatch.setattr(data.BopSource, "__getitem__", real_getitem)
    calls.clear()
    assert records.build(ix2, REACH, 10, progress=False) == folder
    assert _files(folder) == _files(ref)
    # A finished store is found, not rebuilt.
    monkeypatch.setattr(data.BopSource, "__getitem__", dying)
    assert records.build(ix2, REACH, 10, progress=False) == folder


def test_a_build_stopped_by_a_full_disk_resumes_to_the_same_store(dataset, tmp_path,
                                                                   monkeypatch):
    """Issue 38: the disk fills up at the second flush; the error names the store and the bytes
    the rest needs; once space is freed the same call finishes the same store."""
    from zebrajax import storage
    from tests.test_writers import _FailAfter

    ix = data.index_split(dataset, "train_pbr", 1, 0.0)
    ix2 = data.index_split(dataset, "train_pbr", 1, 0.0, codes_dir=str(tmp_path / "codes"))
    os.symlink(ix.codes_dir, ix2.codes_dir)
    ref = records.build(ix, REACH, 10, progress=False)
    monkeypatch.setattr(records, "_FLUSH_EVERY", 2)
    fail = _FailAfter(2)  # the new store's meta.json, the flush at 2; the flush at 4 fails
    monkeypatch.setattr(storage, "_write_file", fail)
    with pytest.raises(storage.DiskFull) as e:
        records.build(ix2, REACH, 10, progress=False)
    folder = records.store_dir(ix2, records.fingerprint(ix2, REACH, 10))
    assert folder in str(e.value) and f"records of {len(ix2) - 2} more instances" in str(e.value)
    assert e.value.needed and e.value.needed > 0
    assert json.load(open(os.path.join(folder, "meta.json")))["done"] == 2
    monkeypatch.setattr(storage, "_write_file", fail.real)
    assert records.build(ix2, REACH, 10, progress=False) == folder
    assert _files(folder) == _files(ref)


def test_new_labels_or_crop_settings_give_a_new_store(dataset, tmp_path):
    import shutil
    root = tmp_path / "ds"
    shutil.copytree(dataset, root, symlinks=True)
    ix = data.index_split(root, "train_pbr", 3, 0.0)
    first = records.build(ix, REACH, 10, progress=False)
    assert records.build(ix, records.Reach(scale=2.0, shift=0.25), 10, progress=False) != first
    path = data.code_map_path(ix.codes_dir, int(ix.scene_id[0]), int(ix.im_id[0]),
                              int(ix.gt_id[0]))
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # labels rendered again
    assert records.build(ix, REACH, 10, progress=False) != first
    assert records.build(ix, REACH, 10, progress=False) == records.build(ix, REACH, 10,
                                                                         progress=False)


def test_codes_too_long_for_the_store_are_named(dataset):
    ix = data.index_split(dataset, "train_pbr", 1, 0.0)
    with pytest.raises(ValueError, match=r"_codes.*does not fit 8 bits"):
        records.build(ix, REACH, 8, progress=False)


def test_reach_from_config():
    c = config.base()
    assert records.Reach.from_config(c) == records.Reach(scale=1.25 * 1.5, shift=0.25)
    c.zoom_in = False
    assert records.Reach.from_config(c) == records.Reach(scale=1.5, shift=0.0)
    c.zoom_in, c.zoom_scale = True, (0.5, 0.9)
    assert records.Reach.from_config(c) == records.Reach(scale=1.5, shift=0.25)


def test_training_data_from_records_equal_decoded_batches(dataset):
    c = config.base()
    c.dataset_root = str(dataset)
    c.objects = (1, 3)
    c.train_splits, c.split_batch = ("train_pbr",), (4,)
    c.input_size, c.net.bits, c.min_visib_fract = 64, 10, 0.0
    c.augment_color = False
    c.objects_per_network = "all"
    dec = loop.build_data(c, (1, 3))
    c.loader = "records"
    rec = loop.build_data(c, (1, 3), progress=False)
    for k in range(3):
        a, b = dec[k], rec[k]
        assert a.keys() - {"origin", "image_size"} == b.keys() - {"origin", "image_size"}
        np.testing.assert_array_equal(a["crop"], b["crop"])
        np.testing.assert_array_equal(a["obj_id"], b["obj_id"])
        assert np.mean(a["codes"] == b["codes"]) >= 0.999
        assert np.abs(a["image"].astype(int) - b["image"]).max() <= 1
    c.loader = "records?"
    with pytest.raises(ValueError, match="loader must be one of"):
        config.validate(c)

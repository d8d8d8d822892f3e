"""transforms: boxes, crop affines vs hand computations, exact warps, colour ops in closed form."""

import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from zebrajax.data import augment
from zebrajax.data import crops
from zebrajax.data import transforms

# --------------------------------------------------------------------------------------------
# Boxes.
# --------------------------------------------------------------------------------------------


def test_pad_box_is_the_padded_float_box():
    assert crops.pad_box([10, 20, 31, 40], 1.5) == (25.5, 40.0, 46.5, 60.0)
    assert crops.pad_box([0, 0, 5, 7], 1.0) == (2.5, 3.5, 5.0, 7.0)
    assert crops.pad_box([4, 0, 0, 7], 1.0) == (4.0, 3.5, 1.0, 7.0)  # w = 0: one pixel column
    with pytest.raises(ValueError, match="negative"):
        crops.pad_box([-1, -1, -1, -1])
    with pytest.raises(ValueError, match="4 finite"):
        crops.pad_box([0, 0, 7])


def test_zoom_in_box_statistics():
    rng = np.random.default_rng(0)
    x, y, w, h = 100.0, 50.0, 40.0, 80.0
    boxes = np.array([crops.zoom_in_box([x, y, w, h], rng) for _ in range(4000)])
    cx, cy, bw, bh = boxes.T
    sx, sy = (cx - (x + w / 2)) / w, (cy - (y + h / 2)) / h
    s = bw / (w * 1.5)
    np.testing.assert_allclose(bh / bw, h / w)  # one scale for both axes: aspect kept
    assert sx.min() >= -0.25 and sx.max() <= 0.25 and sy.min() >= -0.25 and sy.max() <= 0.25
    assert s.min() >= 0.75 and s.max() <= 1.25
    # Uniform: the ranges are filled and the means / variances are those of U[a, b].
    for v, lo, hi in ((sx, -0.25, 0.25), (sy, -0.25, 0.25), (s, 0.75, 1.25)):
        assert v.min() < lo + 0.01 and v.max() > hi - 0.01
        assert abs(v.mean() - (lo + hi) / 2) < 0.01
        assert abs(v.var() - (hi - lo) ** 2 / 12) < 0.002
    assert abs(np.corrcoef(sx, sy)[0, 1]) < 0.05 and abs(np.corrcoef(sx, s)[0, 1]) < 0.05


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-50, 600), y=st.floats(-50, 400), w=st.floats(1, 300), h=st.floats(1, 300),
       seed=st.integers(0, 2**32 - 1), pad=st.floats(1.0, 2.0))
def test_zoom_in_box_ranges_any_box(x, y, w, h, seed, pad):
    cx, cy, bw, bh = crops.zoom_in_box([x, y, w, h], np.random.default_rng(seed), padding=pad)
    s = bw / (w * pad)
    assert 0.75 - 1e-9 <= s <= 1.25 + 1e-9
    assert bh == pytest.approx(h * s * pad, rel=1e-9)
    assert abs(cx - x - w / 2) <= 0.25 * w + 1e-9 and abs(cy - y - h / 2) <= 0.25 * h + 1e-9


# --------------------------------------------------------------------------------------------
# Crop affines.
# --------------------------------------------------------------------------------------------


def test_crop_square_resize_by_hand():
    # Square box: S = 64 at (68, 18), 128 px: scale 2, u = 2 (x - 68) - 0.5.
    A = crops.crop_affine((100, 50, 64, 64), 128)
    np.testing.assert_allclose(A, [[2, 0, -136.5], [0, 2, -36.5]])
    # Non-square: S = max(80, 40) = 80, left/top edges 60, 10; scale 128 / 80 = 1.6.
    A = crops.crop_affine((100, 50, 80, 40), 128)
    np.testing.assert_allclose(A, [[1.6, 0, -60 * 1.6 - 0.5], [0, 1.6, -10 * 1.6 - 0.5]])
    # Partly outside the image: nothing is clipped (S = 100, edges at -40, -20).
    A = crops.crop_affine((10, 30, 100, 60), 256, image_size=(320, 240))
    np.testing.assert_allclose(A, [[2.56, 0, 40 * 2.56 - 0.5], [0, 2.56, 20 * 2.56 - 0.5]])
    # Output pixel centres go back to x0 + (j + 0.5) S / out.
    j = np.arange(256)
    back = crops.apply_affine(crops.invert_affine(A), np.stack([j, j], 1))
    np.testing.assert_allclose(back[:, 0], -40 + (j + 0.5) * 100 / 256, atol=1e-9)
    np.testing.assert_allclose(back[:, 1], -20 + (j + 0.5) * 100 / 256, atol=1e-9)
    # The window's edges go to the map's edges.
    np.testing.assert_allclose(crops.apply_affine(A, [[-40, -20], [60, 80]]),
                               [[-0.5, -0.5], [255.5, 255.5]])


def test_crop_resize_by_hand():
    W, H = 320, 240
    # Inside the image: stretched, separate scales 128/80 and 128/40.
    A = crops.crop_affine((100, 50, 80, 40), 128, "crop_resize", (W, H))
    np.testing.assert_allclose(A, [[1.6, 0, -60 * 1.6 - 0.5], [0, 3.2, -30 * 3.2 - 0.5]])
    # Partly outside: x in [-20, 40] -> [-0.5, 40], y in [200, 260] -> [200, 239.5].
    A = crops.crop_affine((10, 230, 60, 60), 128, "crop_resize", (W, H))
    kx, ky = 128 / 40.5, 128 / 39.5
    np.testing.assert_allclose(A, [[kx, 0, 0.5 * kx - 0.5], [0, ky, -200 * ky - 0.5]])
    np.testing.assert_allclose(crops.apply_affine(A, [[-0.5, 200], [40, 239.5]]),
                               [[-0.5, -0.5], [127.5, 127.5]])
    with pytest.raises(ValueError, match="image_size"):
        crops.crop_affine((10, 230, 60, 60), 128, "crop_resize")
    with pytest.raises(ValueError, match="outside"):
        crops.crop_affine((-100, 50, 60, 60), 128, "crop_resize", (W, H))
    with pytest.raises(ValueError, match="unknown crop method"):
        crops.crop_affine((10, 230, 60, 60), 128, "crop_warp")


def test_input_and_output_crops_differ_by_the_half_pixel_scale():
    for box in ((100, 50, 80, 40), (3.3, 200.7, 91.1, 17.2)):
        for method in crops.CROP_METHODS:
            a128 = crops.crop_affine(box, 128, method, (320, 240))
            a256 = crops.crop_affine(box, 256, method, (320, 240))
            np.testing.assert_allclose(crops.compose_affine(crops.scale_affine(2), a128), a256, atol=1e-9)
            np.testing.assert_allclose(crops.compose_affine(crops.invert_affine(a128), a128),
                                       [[1, 0, 0], [0, 1, 0]], atol=1e-12)


# --------------------------------------------------------------------------------------------
# Warps: each output pixel holds the source pixel nearest to A^-1 (j, i).
# --------------------------------------------------------------------------------------------

BOXES = [
    ((160, 120, 100, 100), "crop_square_resize"),  # square, inside
    ((20, 30, 90, 50), "crop_square_resize"),  # non-square, partly outside (left/top)
    ((300, 220, 50, 120), "crop_square_resize"),  # non-square, partly outside (right/bottom)
    ((160.3, 119.8, 400, 300), "crop_square_resize"),  # larger than the image
    ((20, 30, 90, 50), "crop_resize"),
    ((300, 220, 50, 120), "crop_resize"),
    ((160.3, 119.8, 61.7, 33.1), "crop_resize"),
]


def _nearest_candidates(coord):
    """The nearest integer to each float ``coord``, and the other neighbour where ``coord`` is
    within OpenCV's fixed-point precision (1/1024 px) of a tie (else the nearest again)."""
    want = np.floor(coord + 0.5).astype(np.int64)
    frac = coord - np.floor(coord)
    alt = np.where(frac > 0.5, want - 1, want + 1)
    return want, np.where(np.abs(frac - 0.5) < 2e-3, alt, want)


@pytest.mark.parametrize("box,method", BOXES)
@pytest.mark.parametrize("out", [128, 256])
def test_warp_labels_samples_the_nearest_source_pixel(box, method, out):
    W, H = 320, 240
    ys, xs = np.mgrid[0:H, 0:W]
    coded = (ys * W + xs).astype(np.int32)  # each pixel holds its own coordinates
    A = crops.crop_affine(box, out, method, (W, H))
    got = crops.warp_labels(coded, A, out, fill=-1)
    assert got.dtype == np.int32 and got.shape == (out, out)
    i, j = np.mgrid[0:out, 0:out]
    src = crops.apply_affine(crops.invert_affine(A), np.stack([j, i], -1).astype(np.float64))
    ok = np.zeros(got.shape, bool)
    exact = None
    for x in _nearest_candidates(src[..., 0]):
        for y in _nearest_candidates(src[..., 1]):
            inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            expect = np.where(inside, y * W + x, -1)  # outside the image: the fill
            ok |= got == expect
            if exact is None:
                exact = got == expect
    assert ok.all()
    assert exact.mean() > 0.99  # ties are rare
    if method == "crop_square_resize" and (box[0] < 50 or box[2] > 300):
        assert (got == -1).any()  # padding outside the image
    if method == "crop_resize":
        assert (got >= 0).all()  # clipped to the image: no padding


@pytest.mark.parametrize("box,method", BOXES)
def test_warp_image_is_bilinear_at_the_same_points(box, method):
    W, H = 320, 240
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    img = np.stack([xs, ys], -1)  # a linear ramp: bilinear interpolation is exact
    A = crops.crop_affine(box, 256, method, (W, H))
    got = crops.warp_image(img, A, 256)
    i, j = np.mgrid[0:256, 0:256]
    src = crops.apply_affine(crops.invert_affine(A), np.stack([j, i], -1).astype(np.float64))
    x, y = src[..., 0], src[..., 1]
    inner = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    assert inner.mean() > 0.2
    # OpenCV interpolates with 1/32 px weights.
    np.testing.assert_allclose(got[inner], src[inner], atol=1 / 32 + 1e-3)


@pytest.mark.parametrize("dtype,fill", [(np.int32, -1), (np.int64, -7), (np.uint8, 0),
                                        (np.uint16, 65535), (bool, False), (np.float32, -1.0)])
def test_warp_labels_keeps_values_exactly(dtype, fill):
    rng = np.random.default_rng(1)
    if dtype is bool:
        lab = rng.random((240, 320)) < 0.5
    elif np.issubdtype(dtype, np.floating):
        lab = rng.normal(size=(240, 320)).astype(dtype)
    else:
        info = np.iinfo(dtype)
        lo = max(int(info.min), -(2**40))
        hi = min(int(info.max), 2**40)
        lab = rng.integers(lo, hi, size=(240, 320), endpoint=True).astype(dtype)
    lab[0, 0] = np.asarray(fill, dtype)  # the fill value may also occur inside
    for box in ((100, 80, 150, 90), (10, 10, 200, 200), (300, 230, 37.3, 91.7)):
        out = crops.warp_labels(lab, crops.crop_affine(box, 128), 128, fill=fill)
        assert out.dtype == lab.dtype
        assert set(np.unique(out).tolist()) <= set(np.unique(lab).tolist()) | {fill}
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        crops.warp_labels(np.zeros((4, 4, 2), np.uint8), np.eye(2, 3), 8)


def test_warp_labels_big_codes():
    codes = np.full((60, 80), -1, np.int32)
    codes[10:50, 20:60] = np.arange(40 * 40).reshape(40, 40) * 9973 + 2**23
    out = crops.warp_labels(codes, crops.crop_affine((40, 30, 40, 40), 80), 80, fill=-1)
    assert set(np.unique(out).tolist()) <= set(np.unique(codes).tolist())
    assert (out >= 2**23).mean() > 0.9


# --------------------------------------------------------------------------------------------
# Colour operations.
# --------------------------------------------------------------------------------------------


def _const(v, shape=(48, 64, 3)):
    return np.full(shape, v, np.uint8)


def test_add_range_per_channel_and_saturation():
    rng = np.random.default_rng(0)
    vals, mixed = [], 0
    for _ in range(600):
        out = augment.add(_const(100), rng, (-20, 20), per_channel=0.3)
        ch = out[0, 0].astype(int) - 100
        assert np.all(out == out[0, 0])  # one value per channel, the same everywhere
        vals.extend(ch.tolist())
        mixed += len(set(ch.tolist())) > 1
    assert min(vals) == -20 and max(vals) == 20 and set(vals) <= set(range(-20, 21))
    assert 0.2 < mixed / 600 < 0.4  # per_channel=0.3 (ties among 41 values are rare)
    for _ in range(50):
        out = augment.add(_const(100), rng, per_channel=0.0)
        assert len(set(out[0, 0].tolist())) == 1
    np.testing.assert_array_equal(augment.add(_const(250), rng, (20, 20)), _const(255))
    np.testing.assert_array_equal(augment.add(_const(5), rng, (-20, -20)), _const(0))


def test_invert_per_channel():
    rng = np.random.default_rng(0)
    img = np.zeros((8, 8, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 10, 100, 200
    np.testing.assert_array_equal(augment.invert(img, rng, p=1.0), 255 - img)
    np.testing.assert_array_equal(augment.invert(img, rng, p=0.0), img)
    flips = []
    for _ in range(2000):
        out = augment.invert(img, rng, p=0.2, per_channel=1.0)
        f = out[0, 0] != img[0, 0]
        np.testing.assert_array_equal(out[..., f], 255 - img[..., f])
        np.testing.assert_array_equal(out[..., ~f], img[..., ~f])
        flips.append(f)
    flips = np.array(flips)
    np.testing.assert_allclose(flips.mean(0), 0.2, atol=0.03)  # each channel on its own
    assert abs(np.corrcoef(flips[:, 0], flips[:, 1])[0, 1]) < 0.08


def test_multiply_closed_form():
    rng = np.random.default_rng(0)
    ramp = np.tile(np.arange(256, dtype=np.uint8), (4, 1))[..., None].repeat(3, 2)
    for per_channel in (0.0, 1.0):
        for _ in range(30):
            out = augment.multiply(ramp, rng, (0.7, 1.4), per_channel).astype(int)
            for c in range(3):
                f = out[0, 100, c] / 100.0  # trunc(100 f) / 100, within 0.01 of f
                assert 0.7 - 0.01 <= f <= 1.4
                v = np.arange(256)
                expect = np.minimum(np.floor(v * f), 255)
                assert np.all(np.abs(out[0, :, c] - expect) <= np.ceil(v * 0.01) + 1)
            if per_channel == 0.0:
                assert np.all(out[..., 0] == out[..., 1]) and np.all(out[..., 1] == out[..., 2])
    np.testing.assert_array_equal(augment.multiply(_const(100), rng, (1.2, 1.2)), _const(120))
    np.testing.assert_array_equal(augment.multiply(_const(200), rng, (1.4, 1.4)), _const(255))


def test_linear_contrast_around_the_centre():
    rng = np.random.default_rng(0)
    c = augment.CONTRAST_CENTER
    for _ in range(20):  # the centre is a fixed point
        np.testing.assert_array_equal(augment.linear_contrast(_const(c), rng), _const(c))
    lc = augment.linear_contrast
    np.testing.assert_array_equal(lc(_const(c + 20), rng, (2.0, 2.0)), _const(c + 40))
    np.testing.assert_array_equal(lc(_const(c - 20), rng, (0.5, 0.5)), _const(c - 10))
    np.testing.assert_array_equal(augment.linear_contrast(_const(250), rng, (2.0, 2.0)), _const(255))
    ramp = np.arange(256, dtype=np.uint8)[None, :, None].repeat(3, 2)
    for _ in range(30):
        out = augment.linear_contrast(ramp, rng, (0.5, 2.0), 0.3).astype(int)
        d, d0 = out[0] - c, np.arange(256)[:, None] - c
        far = (np.abs(d0[:, 0]) > 10) & (out[0, :, 0] > 0) & (out[0, :, 0] < 255)
        ratio = d[far] / d0[far]
        assert np.all(ratio > 0.5 - 0.1) and np.all(ratio < 2.0 + 0.1)


def test_coarse_dropout_cells_and_fraction():
    rng = np.random.default_rng(0)
    fracs = []
    for _ in range(20):
        m = augment.coarse_dropout_mask((480, 640), rng, p=0.1, size_percent=0.05)
        cells = m.reshape(24, 20, 32, 20)  # 0.05 * (480, 640) = 24 x 32 cells of 20 x 20 px
        assert np.all(cells == cells[:, :1, :, :1])  # whole cells drop
        fracs.append(m.mean())
    assert abs(np.mean(fracs) - 0.1) < 0.01
    out = augment.coarse_dropout(_const(200, (480, 640, 3)), rng)
    assert set(np.unique(out).tolist()) <= {0, 200}
    assert np.all((out == 0).all(-1) == (out == 0).any(-1))  # per_channel=False
    assert augment.coarse_dropout_mask((20, 20), rng, 1.0, 0.05).shape == (20, 20)  # min 3x3 cells


def test_salt_and_pepper_fraction_and_values():
    rng = np.random.default_rng(0)
    img = _const(128, (200, 300, 3))
    out = augment.salt_and_pepper(img, rng, 0.05)
    changed = (out != 128).any(-1)
    assert abs(changed.mean() - 0.05) < 0.005
    v = out[changed]
    assert np.all(v == v[:, :1])  # grey values
    tails = ((v[:, 0] < 64) | (v[:, 0] > 191)).mean()
    assert abs(tails - 2 / 3) < 0.05  # Beta(0.5, 0.5): P(x < 1/4) + P(x > 3/4) = 2/3


def test_blurs_keep_constants_and_mass():
    rng = np.random.default_rng(0)
    for k_angle in (0.0, 45.0, 200.0):
        for d in (-1.0, 0.0, 0.3):
            k = augment.motion_blur_kernel(5, k_angle, d)
            assert k.shape == (5, 5) and k.min() >= 0 and math.isclose(k.sum(), 1.0, rel_tol=1e-5)
    k = augment.motion_blur_kernel(5, 0.0, 0.0)
    np.testing.assert_allclose(k[:, 2], 0.2, atol=1e-6)
    for _ in range(5):
        np.testing.assert_array_equal(augment.motion_blur(_const(77), rng), _const(77))
        np.testing.assert_array_equal(augment.gaussian_blur(_const(77), rng), _const(77))
    dot = np.zeros((31, 31, 3), np.uint8)
    dot[15, 15] = 255
    out = augment.gaussian_blur(dot, rng, (0.9, 0.9))
    assert out[15, 15, 0] < 255 and abs(int(out[..., 0].sum()) - 255) < 12
    np.testing.assert_array_equal(augment.gaussian_blur(dot, rng, (0.0, 0.0)), dot)


def test_color_augment_is_deterministic_per_rng_and_pure():
    img = (np.random.default_rng(3).random((60, 80, 3)) * 255).astype(np.uint8)
    before = img.copy()
    a = augment.color_augment(img, np.random.default_rng(42), p=1.0)
    b = augment.color_augment(img, np.random.default_rng(42), p=1.0)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(img, before)
    assert a.dtype == np.uint8 and a.shape == img.shape
    np.testing.assert_array_equal(augment.color_augment(img, np.random.default_rng(0), p=0.0), img)
    changed = np.mean([not np.array_equal(augment.color_augment(img, np.random.default_rng(s)), img)
                       for s in range(100)])
    assert 0.65 < changed < 0.95  # p = 0.8, and a sequence rarely leaves the image unchanged
    gray = augment.color_augment(img[..., 0], np.random.default_rng(1), p=1.0)
    assert gray.shape == img.shape[:2]


# --------------------------------------------------------------------------------------------
# The strong (GDRNPP) colour augmentation: PIL's ImageEnhance ops against PIL itself.
# --------------------------------------------------------------------------------------------


def _photo_like(seed=0, h=37, w=53):
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w, 3)) * 255).astype(np.uint8)
    img[5:20, 5:30] = (200, 50, 30)  # a flat patch: the smoothing and the grey mean matter
    return img


@pytest.mark.parametrize("name", ["Brightness", "Color", "Contrast", "Sharpness"])
@pytest.mark.parametrize("factor", [0.0, 0.3, 1.0, 2.5, 20.0, 50.0])
def test_enhance_ops_equal_pil(name, factor):
    Image = pytest.importorskip("PIL.Image")
    ImageEnhance = pytest.importorskip("PIL.ImageEnhance")
    ours = {"Brightness": augment.enhance_brightness, "Color": augment.enhance_color,
            "Contrast": augment.enhance_contrast, "Sharpness": augment.enhance_sharpness}[name]
    for seed in range(3):
        img = _photo_like(seed)
        want = np.asarray(getattr(ImageEnhance, name)(Image.fromarray(img)).enhance(factor))
        np.testing.assert_array_equal(ours(img, factor), want)


def test_pil_luma_equals_pil_convert_l():
    Image = pytest.importorskip("PIL.Image")
    img = (np.random.default_rng(5).random((64, 64, 3)) * 255).astype(np.uint8)
    np.testing.assert_array_equal(augment.pil_luma(img),
                                  np.asarray(Image.fromarray(img).convert("L")))


def test_grayscale_and_noise_closed_forms():
    img = _photo_like()
    np.testing.assert_array_equal(augment.grayscale(img, 0.0), img)
    grey = augment.grayscale(img, 1.0).astype(int)
    assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 1] == grey[..., 2]).all()
    half = augment.grayscale(img, 0.5).astype(float)
    np.testing.assert_allclose(half, 0.5 * img + 0.5 * grey, atol=0.51)
    flat = np.full((200, 200, 3), 128, np.uint8)
    noisy = augment.additive_gaussian_noise(flat, np.random.default_rng(0), 10.0).astype(float)
    assert abs(noisy.std() - 10.0) < 0.3 and abs(noisy.mean() - 128.0) < 0.3
    assert np.corrcoef(noisy[..., 0].ravel(), noisy[..., 1].ravel())[0, 1] < 0.05  # per channel


def test_strong_augment_probabilities_and_purity():
    img = _photo_like(h=48, w=64)
    before = img.copy()
    a = augment.strong_augment(img, np.random.default_rng(7), p=1.0)
    np.testing.assert_array_equal(a, augment.strong_augment(img, np.random.default_rng(7), p=1.0))
    np.testing.assert_array_equal(img, before)
    np.testing.assert_array_equal(augment.strong_augment(img, np.random.default_rng(0), p=0.0),
                                  img)
    # p_all = 0.8 and 13 steps at p 0.1-0.5: an image is left unchanged about 20 % of the time
    unchanged = np.mean([np.array_equal(augment.strong_augment(img, np.random.default_rng(s)),
                                        img) for s in range(400)])
    assert 0.14 < unchanged < 0.27


def test_strong_augment_runs_every_step_once_in_a_random_order(monkeypatch):
    calls = []
    steps = tuple((1.0, (lambda i: lambda im, r, f: (calls.append(i), im)[1])(i))
                  for i in range(len(augment.STRONG_STEPS)))
    monkeypatch.setattr(augment, "STRONG_STEPS", steps)
    orders = set()
    for seed in range(10):
        calls.clear()
        augment.strong_augment(_photo_like(), np.random.default_rng(seed), p=1.0)
        assert sorted(calls) == list(range(len(steps)))
        orders.add(tuple(calls))
    assert len(orders) == 10


def test_train_transform_strong_colours():
    e = _raw_sample()
    strong = transforms.TrainTransform.from_defaults(color_kind="strong")
    official = transforms.TrainTransform.from_defaults()
    assert "strong" in repr(strong)
    outs = [strong.random_map(e, np.random.default_rng(s))["image"] for s in range(20)]
    ref = [official.random_map(e, np.random.default_rng(s))["image"] for s in range(20)]
    # the strong one reaches far wider brightness than the official one
    spread = np.ptp([o.mean() for o in outs])
    assert spread > 2 * np.ptp([o.mean() for o in ref])
    with pytest.raises(ValueError, match="color_augmentation"):
        transforms.TrainTransform.from_defaults(color_kind="wild")
    with pytest.raises(ValueError, match="host"):
        transforms.TrainTransform.from_defaults(color_kind="strong", color_on_device=True)


# --------------------------------------------------------------------------------------------
# Grain transforms on an in-memory raw sample.
# --------------------------------------------------------------------------------------------


def _raw_sample():
    H, W = 240, 320
    ys, xs = np.mgrid[0:H, 0:W]
    inside = (np.abs(xs - 150) < 30) & (np.abs(ys - 100) < 20)
    codes = np.where(inside, ys * W + xs, -1).astype(np.int32)
    img = np.stack([xs % 256, ys % 256, (xs + ys) % 256], -1).astype(np.uint8)
    return {"image": img, "mask_visib": inside, "mask": inside, "code_map": codes,
            "K": np.eye(3), "R": np.eye(3), "t": np.array([0.0, 0.0, 500.0]),
            "bbox_visib": np.array([121.0, 81.0, 58.0, 38.0]), "obj_id": 5, "scene_id": 2,
            "im_id": 3, "gt_id": 1, "index": 7}


@pytest.mark.parametrize("method", crops.CROP_METHODS)
def test_train_transform_outputs(method):
    tr = transforms.TrainTransform.from_defaults(method=method)
    tr = pickle.loads(pickle.dumps(tr))
    e = _raw_sample()
    s = tr.random_map(e, np.random.default_rng(0))
    shapes = {k: (np.shape(v), np.asarray(v).dtype) for k, v in s.items()}
    assert shapes["image"] == ((256, 256, 3), np.uint8)
    assert shapes["mask"] == shapes["full_mask"] == ((128, 128), np.uint8)
    assert shapes["codes"] == ((128, 128), np.int32)
    assert shapes["crop"] == ((2, 3), np.float32) and shapes["bbox"] == ((4,), np.float32)
    assert shapes["K"] == shapes["R"] == ((3, 3), np.float32) and shapes["t"] == ((3,), np.float32)
    assert s["obj_id"] == 5 and s["obj_id"].dtype == np.int32 and s["index"] == 7
    assert set(np.unique(s["mask"]).tolist()) <= {0, 1}
    # Every crop pixel maps back to the full-image pixel its code came from.
    back = crops.invert_affine(s["crop"].astype(np.float64))
    i, j = np.nonzero(s["codes"] >= 0)
    src = crops.apply_affine(back, np.stack([j, i], -1).astype(np.float64))
    c = s["codes"][i, j]
    assert np.mean(np.abs(c % 320 - src[:, 0]) <= 0.5 + 1e-3) > 0.99
    assert np.mean(np.abs(c // 320 - src[:, 1]) <= 0.5 + 1e-3) > 0.99
    np.testing.assert_array_equal(s["mask"] == 1, s["codes"] >= 0)
    # Deterministic per rng; the input is not modified.
    s2 = tr.random_map(e, np.random.default_rng(0))
    assert all(np.array_equal(s[k], s2[k]) for k in s)
    np.testing.assert_array_equal(e["code_map"], _raw_sample()["code_map"])
    with pytest.raises(KeyError, match="code_map"):
        tr.random_map({k: v for k, v in e.items() if k != "code_map"}, np.random.default_rng(0))


def test_eval_transform_is_the_padded_box():
    ev = pickle.loads(pickle.dumps(transforms.EvalTransform.from_defaults()))
    e = _raw_sample()
    s = ev.map(e)
    np.testing.assert_allclose(s["bbox"], crops.pad_box(e["bbox_visib"]))
    a = crops.crop_affine(crops.pad_box(e["bbox_visib"]), 128)
    np.testing.assert_allclose(s["crop"], a, rtol=1e-6)
    # The box centre is the crop centre.
    np.testing.assert_allclose(crops.apply_affine(a, s["bbox"][:2]), [63.5, 63.5], atol=1e-5)
    no_labels = {k: v for k, v in e.items() if k not in ("code_map", "mask", "mask_visib")}
    s = ev.map(no_labels)
    assert "codes" not in s and "mask" not in s and s["image"].shape == (256, 256, 3)
    with pytest.raises(ValueError, match="even"):
        transforms.EvalTransform.from_defaults(input_size=255)


# --------------------------------------------------------------------------------------------
# Photos behind the training crops (GDRNPP's background replacement).
# --------------------------------------------------------------------------------------------


def test_list_photos_recursive_sorted_and_errors(tmp_path):
    import cv2

    from zebrajax.formats import photos

    (tmp_path / "b").mkdir()
    for rel in ("b/2.jpg", "a.png", "b/1.PNG"):
        cv2.imwrite(str(tmp_path / rel), np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "notes.txt").write_text("not a photo")
    got = [p[len(str(tmp_path)) + 1:] for p in photos.list_photos(str(tmp_path))]
    assert got == ["a.png", "b/1.PNG", "b/2.jpg"]
    with pytest.raises(FileNotFoundError, match="nope"):
        photos.list_photos(str(tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty"):
        photos.list_photos(str(tmp_path / "empty"))


def test_replace_background_keeps_the_mask_and_fills_the_rest(tmp_path):
    import cv2

    from zebrajax.data import photos
    from zebrajax.formats.photos import Photos

    img = _photo_like(h=40, w=60)
    keep = np.zeros((40, 60), bool)
    keep[10:30, 20:40] = True
    colour = (7, 200, 9)
    path = str(tmp_path / "flat.png")
    cv2.imwrite(path, np.full((50, 70, 3), colour[::-1], np.uint8))  # BGR on disk
    out = photos.replace_background(img, keep, np.random.default_rng(0), Photos([path]))
    np.testing.assert_array_equal(out[keep], img[keep])
    assert (out[~keep] == colour).all()
    # a photo window: every output pixel is a pixel of the (resized) photo's colours
    ramp = np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (8, 1, 3))
    out = photos.replace_background(img, keep, np.random.default_rng(1), Photos([ramp]))
    assert out[~keep].std() > 1  # not one flat colour: a window of the (5-10x scaled) ramp


def test_train_transform_background_photos():
    e = _raw_sample()
    colour = np.array([7, 200, 9], np.uint8)
    tr = transforms.TrainTransform.from_defaults(augment_color=False, background_p=1.0,
                                                 background_photos=[np.full((50, 70, 3), colour)])
    s = tr.random_map(e, np.random.default_rng(0))
    # the output-map mask at input resolution: away from its boundary, inside is the image and
    # outside is the photo
    mask = np.kron(s["mask"], np.ones((2, 2), np.uint8)).astype(bool)
    inner = np.zeros_like(mask)
    inner[4:-4, 4:-4] = True
    far = inner & ~np.kron(_dilated(s["mask"]), np.ones((2, 2), np.uint8)).astype(bool)
    assert far.sum() > 1000
    assert (s["image"][far] == colour).all()
    assert not (s["image"][mask & inner] == colour).all(-1).any()
    with pytest.raises(ValueError, match="background photos"):
        transforms.TrainTransform.from_defaults(background_p=0.5)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        transforms.TrainTransform.from_defaults(background_p=1.5, background_photos=["x.png"])


def test_ufoai_photos_from_an_archive(tmp_path):
    import pickle
    import zipfile

    import cv2

    from zebrajax.formats import photos

    rng = np.random.default_rng(0)
    textured = (rng.random((160, 200, 3)) * 255).astype(np.uint8)
    members = {"textures/tex_nature/bark.jpg": textured,  # kept
               "textures/tex_nature/bark_nm.png": textured,  # a normal map: left out
               "textures/tex_ufo/hull.png": textured,  # a sci-fi folder: left out
               "textures/tex_pics/small.png": textured[:100],  # under 128 px: left out
               "textures/tex_pics/blank.png": np.zeros((200, 200, 3), np.uint8),  # flat
               "textures/tex_mattn/wall.png": textured[:, ::-1]}  # kept
    pk3 = str(tmp_path / "0textures.pk3")
    with zipfile.ZipFile(pk3, "w") as z:
        for name, img in members.items():
            z.writestr(name, cv2.imencode("." + name.rsplit(".", 1)[1], img[..., ::-1])[1].tobytes())
    src = photos.ufoai_photos(pk3)
    assert src.items == ["textures/tex_mattn/wall.png", "textures/tex_nature/bark.jpg"]
    np.testing.assert_array_equal(src.read(0), textured[:, ::-1])  # png: lossless, RGB order
    again = pickle.loads(pickle.dumps(src))  # a loader worker gets paths, opens its own handle
    assert again.read(1).shape == (160, 200, 3)
    with pytest.raises(FileNotFoundError, match="ufoai-textures"):
        photos.ufoai_photos(str(tmp_path / "missing.pk3"))


def _dilated(m, r=2):
    import cv2

    return cv2.dilate(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0

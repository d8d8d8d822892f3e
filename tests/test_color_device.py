"""training.color: the official colour augmentation on the device, against the host (OpenCV) path."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zebrajax import config
from zebrajax.data import augment, crops, transforms
from zebrajax.data import pipeline as data
from zebrajax.training import color
from tests.helpers import synthetic_dataset


def _identity_crop(size: int) -> jnp.ndarray:
    """The output-map affine whose input crop is the image itself (u_in = x)."""
    return jnp.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25]], jnp.float32)


def _smooth(shape, seed):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (shape[0] // 8, shape[1] // 8, 3)).astype(np.uint8)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


@pytest.mark.parametrize("seed", range(6))
def test_motion_kernel_equals_opencvs(seed):
    rng = np.random.default_rng(seed)
    angle, direction = rng.uniform(0, 360), rng.uniform(-1, 1)
    want = augment.motion_blur_kernel(5, angle, direction)
    got = np.asarray(color.motion_kernel(jnp.float32(angle), jnp.float32(direction)))
    np.testing.assert_allclose(got, want, atol=0.01)  # OpenCV interpolates at 1/32 px


def test_sources_of_the_identity_crop_are_the_pixels():
    x, y, kx, ky = color._sources(_identity_crop(16), 16)
    g = np.arange(16)
    np.testing.assert_allclose(np.asarray(x), np.broadcast_to(g, (16, 16)), atol=1e-4)
    np.testing.assert_allclose(np.asarray(y), np.broadcast_to(g[:, None], (16, 16)), atol=1e-4)
    assert float(kx) == pytest.approx(1.0) and float(ky) == pytest.approx(1.0)


def test_blurs_at_zoom_one_equal_opencv():
    img = _smooth((64, 64), 0)
    inner = np.s_[6:-6, 6:-6]
    for sigma in (0.3, 0.7, 0.99):
        got = np.asarray(color.gaussian_blur(jnp.asarray(img, jnp.float32), sigma, 1.0, 1.0))
        want = cv2.GaussianBlur(img, (5, 5), sigmaX=sigma, sigmaY=sigma,
                                borderType=cv2.BORDER_REFLECT_101)
        assert np.abs(got[inner] - want[inner]).max() <= 1.0
    for angle, direction in ((10.0, 0.0), (77.0, 0.6), (200.0, -0.9)):
        got = np.asarray(color.motion_blur(jnp.asarray(img, jnp.float32), angle, direction,
                                           1.0, 1.0))
        k = augment.motion_blur_kernel(5, angle, direction)
        want = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT_101)
        assert np.abs(got[inner] - want[inner]).max() <= 2.0


def test_blur_at_zoom_two_is_the_blurred_image_zoomed():
    """Blurring the 2x crop with the scaled kernel ~ zooming the blurred full image."""
    full = _smooth((96, 96), 1)
    box = (48.0, 48.0, 48.0, 48.0)  # a 48-px window -> a 96-px input crop: zoom 2
    a_out = crops.crop_affine(box, 48, "crop_square_resize")
    a_in = crops.compose_affine(crops.scale_affine(2), a_out)
    crop = crops.warp_image(full, a_in, 96)
    inner = np.s_[12:-12, 12:-12]
    for sigma in (0.5, 0.9):
        want = crops.warp_image(cv2.GaussianBlur(full, (5, 5), sigma, sigma,
                                                 borderType=cv2.BORDER_REFLECT_101), a_in, 96)
        got = np.asarray(color.gaussian_blur(jnp.asarray(crop, jnp.float32), sigma, 2.0, 2.0))
        assert np.abs(got[inner] - want[inner].astype(float)).mean() < 1.0
    k = augment.motion_blur_kernel(5, 30.0, 0.3)
    want = crops.warp_image(cv2.filter2D(full, -1, k, borderType=cv2.BORDER_REFLECT_101), a_in, 96)
    got = np.asarray(color.motion_blur(jnp.asarray(crop, jnp.float32), 30.0, 0.3, 2.0, 2.0))
    assert np.abs(got[inner] - want[inner].astype(float)).mean() < 1.0


def test_salt_and_dropout_act_on_full_image_pixels_and_cells():
    """At zoom one the salt hits p of the pixels with arcsine-law values, and the dropout is
    constant on the full image's grid cells (OpenCV's nearest upscaling of an index grid)."""
    W = H = 120
    img = jnp.full((H, W, 3), 128.0)
    x, y, _, _ = color._sources(_identity_crop(W), W)
    nb = color._neighbours(x, y, W, H)
    hit, values = [], []
    hs = ws = max(int(H * 0.05), 3)
    cell_id = cv2.resize(np.arange(hs * ws, dtype=np.float32).reshape(hs, ws), (W, H),
                         interpolation=cv2.INTER_NEAREST).astype(int)
    drops = []
    for s in range(40):
        out = np.asarray(color.salt_and_pepper(img, nb, W, jnp.uint32(s)))
        changed = (out != 128).any(-1)
        hit.append(changed.mean())
        values.extend(out[changed][:, 0].tolist())
        d = np.asarray(color.coarse_dropout(img, nb, W, H, jnp.uint32(s)))[:, :, 0] == 0
        for c in np.unique(cell_id):
            assert len(np.unique(d[cell_id == c])) == 1
        drops.append(d.mean())
    assert abs(np.mean(hit) - 0.05) < 0.006
    v = np.asarray(values) / 255.0
    assert abs(np.mean(v < 0.1) - 2 / np.pi * np.arcsin(np.sqrt(0.1))) < 0.03  # arcsine CDF
    assert abs(np.mean(drops) - 0.1) < 0.03


def test_point_ops_follow_imgaugs_uint8_rules():
    """Multiply and LinearContrast clip and truncate as imgaug's uint8 tables (float64 there,
    float32 here: exact products like 10 x 1.3 may land one level lower)."""
    ramp = jnp.asarray(np.arange(256, dtype=np.float32)[None, :, None].repeat(3, 2))
    c = augment.CONTRAST_CENTER
    for f in (0.71, 1.3, 1.39):
        got = np.asarray(color._u8(ramp * f))[0, :, 0]
        want = np.clip(np.arange(256) * f, 0, 255).astype(np.uint8)
        assert np.abs(got - want).max() <= 1 and np.mean(got == want) > 0.95
    for a in (0.55, 1.7):
        got = np.asarray(color._u8(c + a * (ramp - c)))[0, :, 0]
        want = np.clip(c + a * (np.arange(256.0) - c), 0, 255).astype(np.uint8)
        assert np.abs(got - want).max() <= 1 and np.mean(got == want) > 0.95


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    """Raw samples of a 320x240 synthetic dataset (objects 1-3)."""
    root = synthetic_dataset(tmp_path_factory.mktemp("color_ds"), 4, seed=5)
    out = []
    for o in (1, 2, 3):
        src = data.BopSource(data.index_split(root, "train_pbr", o, 0.1))
        out += [src[i] for i in range(min(len(src), 2))]
    return out


def _stats(img):
    g = img.astype(np.float32).mean(-1)
    lap = np.abs(4 * g[1:-1, 1:-1] - g[:-2, 1:-1] - g[2:, 1:-1] - g[1:-1, :-2] - g[1:-1, 2:])
    return (img.mean(), img.std(), (img.max(-1) == 0).mean(), lap.mean())


@pytest.mark.slow
def test_device_augmentation_is_distributed_as_the_host_one(samples):
    """Over 80 draws per sample: the crops' mean, spread, black-pixel fraction and
    high-frequency energy (mean |Laplacian|) agree between host and device paths (4 SE + 3 %)."""
    host_tr = transforms.TrainTransform.from_defaults(input_size=96)
    dev_tr = transforms.TrainTransform.from_defaults(input_size=96, color_on_device=True)
    host_stats, dev_stats = [], []
    fn = jax.jit(color.augment_batch)
    for j, e in enumerate(samples):
        imgs, crops_, sizes = [], [], []
        for s in range(80):
            a = host_tr.random_map(e, np.random.default_rng([j, s]))
            host_stats.append(_stats(a["image"]))
            b = dev_tr.random_map(e, np.random.default_rng([j, s, 1]))
            imgs.append(b["image"])
            crops_.append(b["crop"])
            sizes.append(b["image_size"])
        out = np.asarray(fn(jax.random.key(j), jnp.asarray(np.stack(imgs)),
                            jnp.asarray(np.stack(crops_)), jnp.asarray(np.stack(sizes))))
        dev_stats += [_stats(o) for o in out]
    h, d = np.array(host_stats), np.array(dev_stats)
    se = np.sqrt(h.var(0) / len(h) + d.var(0) / len(d))
    diff = np.abs(h.mean(0) - d.mean(0))
    assert np.all(diff < 4 * se + 0.03 * np.abs(h.mean(0))), (h.mean(0), d.mean(0), se)


def test_transform_leaves_colour_to_the_device(samples):
    e = samples[0]
    plain = transforms.TrainTransform.from_defaults(input_size=64, augment_color=False)
    dev = transforms.TrainTransform.from_defaults(input_size=64, color_on_device=True)
    a = plain.random_map(e, np.random.default_rng(3))
    b = dev.random_map(e, np.random.default_rng(3))
    np.testing.assert_array_equal(a["image"], b["image"])  # no host colour draw, same zoom box
    np.testing.assert_array_equal(b["image_size"], [e["image"].shape[1], e["image"].shape[0]])
    c = config.base()
    c.augment_on_device = True
    assert transforms.TrainTransform.from_config(c).color_on_device


@pytest.mark.slow
def test_train_step_augments_on_the_device_deterministically():
    from functools import partial

    from zebrajax.model import losses, network
    from zebrajax.training import state as state_lib
    from zebrajax.training.step import train_step
    from tests.helpers import random_batch

    c = config.load("experiments/quickstart.py")
    c.backbone_weights = ""
    tx = state_lib.make_optimizer(c)
    st = state_lib.create(c, jax.random.key(0), tx)
    batch = random_batch(4, c.input_size, c.net.bits)
    batch["crop"] = np.tile(np.asarray(_identity_crop(c.input_size))[None], (4, 1, 1))
    batch["image_size"] = np.full((4, 2), c.input_size, np.int32)
    step = jax.jit(partial(train_step, net=network.make_net(c),
                           loss_cfg=losses.LossConfig.from_config(c), tx=tx, bgr=False,
                           device_color=True))
    plain = jax.jit(partial(train_step, net=network.make_net(c),
                            loss_cfg=losses.LossConfig.from_config(c), tx=tx, bgr=False))
    m1 = step(st, batch)[1]
    m2 = step(st, batch)[1]
    m0 = plain(st, batch)[1]
    assert float(m1["loss"]) == float(m2["loss"])
    assert float(m1["loss"]) != float(m0["loss"])

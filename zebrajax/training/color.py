"""The official colour augmentation on the device, inside the jitted step (``augment_on_device``).

The host path (:func:`zebrajax.data.augment.color_augment`) augments the full image and then
crops it.  Here the host only crops, and each op runs on the (B, S, S, 3) input crops with its
sizes taken from the full image, through the crop's affine (``batch["crop"]``, the output map's;
the input's is ``scale_affine(2) o crop``) and the full image's size (``batch["image_size"]``):

- SaltAndPepper and CoarseDropout act on full-image pixels: each crop pixel's four bilinear
  source pixels are tested (salt per pixel, dropout per full-image grid cell, both by a hash of
  the pixel or cell and the sample's seed) and the pixel mixes its own value with the salt
  value / zero by their bilinear weights.  That is what warping the augmented image gives
  where the image is locally smooth.
- MotionBlur (5 px) and GaussianBlur (sigma in full-image px) are scaled to crop px by the
  crop's zoom in x and y (kernels up to 21 x 21, so zooms up to 4x are exact in scale).
- Add, Invert, Multiply and LinearContrast are per pixel and commute with bilinear warping up
  to their clipping and uint8 truncation, which is applied after each op as in imgaug.

Probabilities, parameter ranges, per-channel rules and the op order are
:data:`zebrajax.data.augment.COLOR_STEPS`'s; a sample's draws are a function of the step's key
and its row.  Equal in distribution to the host path up to those approximations:
``tests/test_color_device.py`` compares them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from zebrajax.data import augment as host

RADIUS = 10  # the crop-space blur kernels' radius (21 taps)
_C = host.OFFICIAL_COLOR  # the parameters, shared with the host ops


def _hash(x: jax.Array) -> jax.Array:
    """A 32-bit integer hash (lowbias32), uint32 -> uint32."""
    x = x.astype(jnp.uint32)
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _uniform_hash(ids: jax.Array, seed: jax.Array) -> jax.Array:
    """U[0, 1) per id, independent across ids and seeds."""
    h = _hash(ids.astype(jnp.uint32) ^ _hash(seed.astype(jnp.uint32) + jnp.uint32(0x9E3779B9)))
    return (h >> 8).astype(jnp.float32) / float(1 << 24)


def _u8(x: jax.Array) -> jax.Array:
    """imgaug's uint8 result: clip to [0, 255] and truncate."""
    return jnp.floor(jnp.clip(x, 0.0, 255.0))


# --------------------------------------------------------------------------------------------
# Geometry: each crop pixel's source in the full image.
# --------------------------------------------------------------------------------------------


def _input_affine(crop: jax.Array) -> jax.Array:
    """The output map's affine (2, 3) -> the input crop's: u_in = 2 u_out + 0.5."""
    return jnp.concatenate([2.0 * crop[:, :2], 2.0 * crop[:, 2:] + 0.5], axis=1)


def _sources(crop: jax.Array, size: int) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Full-image (x, y) of every input-crop pixel centre, (S, S) each, and the zoom (kx, ky)."""
    A = _input_affine(crop.astype(jnp.float32))
    M = jnp.concatenate([A, jnp.array([[0.0, 0.0, 1.0]])], axis=0)
    inv = jnp.linalg.inv(M)
    g = jnp.arange(size, dtype=jnp.float32)
    u, v = jnp.meshgrid(g, g)
    x = inv[0, 0] * u + inv[0, 1] * v + inv[0, 2]
    y = inv[1, 0] * u + inv[1, 1] * v + inv[1, 2]
    return x, y, A[0, 0], A[1, 1]


def _neighbours(x, y, W, H):
    """The four bilinear source pixels: (ix, iy, weight, inside) each (4, S, S)."""
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    ix = jnp.stack([x0, x0 + 1, x0, x0 + 1]).astype(jnp.int32)
    iy = jnp.stack([y0, y0, y0 + 1, y0 + 1]).astype(jnp.int32)
    w = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    return ix, iy, w, inside


# --------------------------------------------------------------------------------------------
# Ops on one (S, S, 3) float image with explicit parameters.
# --------------------------------------------------------------------------------------------


def salt_and_pepper(img, nb, W, seed, p: float = _C.salt_p):
    """Each full-image pixel is salt with probability p; value 255 * Beta(0.5, 0.5) rounded
    (the arcsine law: sin^2(pi u / 2))."""
    ix, iy, w, inside = nb
    ids = iy * W + ix
    hit = inside & (_uniform_hash(ids, seed) < p)
    val = jnp.round(255.0 * jnp.sin(0.5 * jnp.pi * _uniform_hash(ids, seed + 1)) ** 2)
    ws = jnp.sum(jnp.where(hit, w, 0.0), 0)
    vs = jnp.sum(jnp.where(hit, w * val, 0.0), 0)
    return jnp.round(img * (1.0 - ws)[..., None] + vs[..., None])


def coarse_dropout(img, nb, W, H, seed, p: float = _C.dropout_p,
                   size_percent: float = _C.dropout_size):
    """Full-image grid cells (as :func:`zebrajax.data.augment.coarse_dropout_mask`: cell
    floor(x ws / W)) dropped with probability p; a crop pixel keeps the weight of its source
    pixels outside dropped cells."""
    ix, iy, w, inside = nb
    hs = jnp.maximum(jnp.floor(H * size_percent), 3).astype(jnp.int32)
    ws_ = jnp.maximum(jnp.floor(W * size_percent), 3).astype(jnp.int32)
    cx = jnp.minimum((ix * ws_) // W, ws_ - 1)
    cy = jnp.minimum((iy * hs) // H, hs - 1)
    drop = inside & (_uniform_hash(cy * ws_ + cx, seed + 2) < p)
    keep = 1.0 - jnp.sum(jnp.where(drop, w, 0.0), 0)
    return jnp.round(img * keep[..., None])


def _bilinear(image, xs, ys):
    """``image`` (h, w) sampled bilinearly at (xs, ys) (any shape), zero outside it: the four
    source pixels of :func:`_neighbours`."""
    h, w = image.shape
    ix, iy, wt, inside = _neighbours(xs, ys, w, h)
    vals = image[jnp.clip(iy, 0, h - 1), jnp.clip(ix, 0, w - 1)]
    return jnp.sum(jnp.where(inside, wt * vals, 0.0), 0)


def _normalised(m):
    """``m`` / its sum, or the centred identity kernel where nothing is left."""
    s = jnp.sum(m)
    ident = jnp.zeros_like(m).at[m.shape[0] // 2, m.shape[1] // 2].set(1.0)
    return jnp.where(s > 0, m / jnp.where(s > 0, s, 1.0), ident)


def motion_kernel(angle_deg, direction, k: int = 5) -> jax.Array:
    """imgaug's MotionBlur kernel (k, k) as :func:`zebrajax.data.augment.motion_blur_kernel`:
    a vertical line of weights linspace((d + 1) / 2, 1 - (d + 1) / 2), rotated about the centre
    by bilinear sampling (OpenCV's warpAffine of getRotationMatrix2D), normalised."""
    dn = (direction + 1.0) / 2.0
    line = dn + (1.0 - 2.0 * dn) * jnp.arange(k, dtype=jnp.float32) / (k - 1)
    src = jnp.zeros((k, k), jnp.float32).at[:, k // 2].set(line)
    c = (k - 1) / 2.0
    a = jnp.deg2rad(angle_deg)
    ca, sa = jnp.cos(a), jnp.sin(a)
    g = jnp.arange(k, dtype=jnp.float32)
    X, Y = jnp.meshgrid(g, g)
    # getRotationMatrix2D(angle) maps src -> dst; warpAffine samples src at M^-1 (dst).
    xs = ca * (X - c) - sa * (Y - c) + c
    ys = sa * (X - c) + ca * (Y - c) + c
    return _normalised(_bilinear(src, xs, ys))


def _sample_kernel(kernel, kx, ky):
    """A (k, k) full-pixel kernel as a (2R+1)^2 crop-pixel kernel: the bilinear interpolation of
    ``kernel`` at (du / kx, dv / ky), normalised."""
    c = (kernel.shape[0] - 1) / 2.0
    d = jnp.arange(-RADIUS, RADIUS + 1, dtype=jnp.float32)
    DU, DV = jnp.meshgrid(d, d)
    return _normalised(_bilinear(kernel, DU / kx + c, DV / ky + c))


def _filter(img, kernel2d):
    """(S, S, 3) image correlated with a (kh, kw) kernel per channel (odd sides, reflect-101
    border: OpenCV's filter2D)."""
    ry, rx = kernel2d.shape[0] // 2, kernel2d.shape[1] // 2
    x = jnp.pad(img, ((ry, ry), (rx, rx), (0, 0)), mode="reflect")
    k = jnp.broadcast_to(kernel2d[:, :, None, None], kernel2d.shape + (1, 3))
    out = jax.lax.conv_general_dilated(x[None], k, (1, 1), "VALID",
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                       feature_group_count=3)
    return out[0]


def motion_blur(img, angle, direction, kx, ky):
    kernel = motion_kernel(angle, direction, _C.motion_k)
    return jnp.round(_filter(img, _sample_kernel(kernel, kx, ky)))


def gaussian_blur(img, sigma, kx, ky):
    """imgaug's GaussianBlur(sigma in full-image px): OpenCV's 5-tap kernel (sigma < 1) in crop
    px, sigma * k and +-2 k px in each axis; no-op below sigma 1e-3."""
    d = jnp.arange(-RADIUS, RADIUS + 1, dtype=jnp.float32)

    def g1(k):
        s = jnp.maximum(sigma * k, 1e-6)
        w = jnp.where(jnp.abs(d) <= 2.0 * k + 0.5, jnp.exp(-0.5 * (d / s) ** 2), 0.0)
        return w / jnp.sum(w)

    out = jnp.round(_filter(_filter(img, g1(ky)[:, None]), g1(kx)[None, :]))  # separable
    return jnp.where(sigma < 1e-3, img, out)


def _channel_draw(key, per_channel: float, draw):
    """imgaug's per_channel=q: with probability q one value per channel, else one for all."""
    k1, k2 = jax.random.split(key)
    v = draw(k2, (3,))
    one = jax.random.uniform(k1) >= per_channel
    return jnp.where(one, v[0], v)


# --------------------------------------------------------------------------------------------
# One sample, one batch.
# --------------------------------------------------------------------------------------------


def augment_one(key, img, crop, image_size):
    """The official sequence on one (S, S, 3) uint8 crop (see the module doc)."""
    S = img.shape[0]
    W, H = image_size[0], image_size[1]
    x, y, kx, ky = _sources(crop, S)
    nb = _neighbours(x, y, W, H)
    ks = jax.random.split(key, 12)
    gates = jax.random.uniform(ks[0], (10,))
    on = gates[0] < _C.p_all
    fire = [on & (gates[1 + i] < p) for i, p in enumerate(_C.step_p)]
    seed = jax.random.bits(ks[1], (), jnp.uint32)
    im = img.astype(jnp.float32)
    im = jnp.where(fire[0], salt_and_pepper(im, nb, W, seed, _C.salt_p), im)
    angle = jax.random.uniform(ks[2], (), minval=0.0, maxval=360.0)
    direction = jax.random.uniform(ks[3], (), minval=-1.0, maxval=1.0)
    im = jnp.where(fire[1], motion_blur(im, angle, direction, kx, ky), im)
    im = jnp.where(fire[2], coarse_dropout(im, nb, W, H, seed, _C.dropout_p, _C.dropout_size), im)
    sigma = jax.random.uniform(ks[4], (), minval=_C.blur_sigma[0], maxval=_C.blur_sigma[1])
    im = jnp.where(fire[3], gaussian_blur(im, sigma, kx, ky), im)
    add = _channel_draw(ks[5], _C.add_per_channel, lambda k, s: jax.random.randint(
        k, s, _C.add[0], _C.add[1] + 1).astype(jnp.float32))
    im = jnp.where(fire[4], _u8(im + add), im)
    flip = jax.random.uniform(ks[6], (3,)) < _C.invert_p  # per channel (invert_per_channel 1)
    im = jnp.where(fire[5], jnp.where(flip, 255.0 - im, im), im)
    mul1 = _channel_draw(ks[7], _C.multiply_per_channel[0], lambda k, s: jax.random.uniform(
        k, s, minval=_C.multiply[0], maxval=_C.multiply[1]))
    im = jnp.where(fire[6], _u8(im * mul1), im)
    # the second Multiply: per_channel 0, one value for the three channels
    mul2 = jax.random.uniform(ks[8], (), minval=_C.multiply[0], maxval=_C.multiply[1])
    im = jnp.where(fire[7], _u8(im * mul2), im)
    a = _channel_draw(ks[9], _C.contrast_per_channel, lambda k, s: jax.random.uniform(
        k, s, minval=_C.contrast[0], maxval=_C.contrast[1]))
    c = float(host.CONTRAST_CENTER)
    im = jnp.where(fire[8], _u8(c + a * (im - c)), im)
    return jnp.clip(im, 0, 255).astype(jnp.uint8)


def augment_batch(key, images, crops, image_sizes):
    """(B, S, S, 3) uint8 crops -> augmented, row r with ``fold_in(key, r)``."""
    keys = jax.vmap(lambda r: jax.random.fold_in(key, r))(jnp.arange(images.shape[0]))
    return jax.vmap(augment_one)(keys, images, crops.astype(jnp.float32),
                                 image_sizes.astype(jnp.int32))


def step_key(seed: int, step) -> jax.Array:
    """The augmentation key of a step: a function of the run's seed and the step alone."""
    return jax.random.fold_in(jax.random.key(np.uint32(seed) ^ np.uint32(0xC0105)), step)

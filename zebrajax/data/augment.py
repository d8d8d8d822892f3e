"""The official colour augmentation (imgaug's sequence, rebuilt in NumPy/OpenCV).

One small function per operation, each ``(H, W, C) uint8, rng -> (H, W, C) uint8`` with the rng
as an argument (no global RNG); :func:`color_augment` runs them in the official order and
probabilities (:data:`COLOR_STEPS`), with imgaug's uint8 semantics.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


# --------------------------------------------------------------------------------------------
# Colour augmentation (imgaug semantics for uint8).
# Each op: (H, W, C) uint8 in, (H, W, C) uint8 out, rng as an argument.
# --------------------------------------------------------------------------------------------


def _channel_values(rng: np.random.Generator, draw, per_channel: float, n: int) -> np.ndarray:
    """imgaug's per_channel=q: with probability q one value per channel, else one for all.

    ``draw(size)`` returns ``size`` samples.  Returns (n,) values.
    """
    if per_channel >= 1.0 or (per_channel > 0.0 and rng.random() < per_channel):
        return np.asarray(draw(n))
    return np.repeat(np.asarray(draw(1)), n)


def _apply_tables(img: np.ndarray, tables: np.ndarray) -> np.ndarray:
    """Per-channel lookup: ``tables`` (C, 256) float values, clipped to [0, 255] and truncated to
    uint8 (imgaug's ``clip`` + ``astype``)."""
    lut = np.clip(tables, 0, 255).astype(np.uint8)  # (C, 256)
    out = np.empty_like(img)
    for c in range(img.shape[2]):
        out[:, :, c] = cv2.LUT(img[:, :, c], lut[c])
    return out


def _as_hwc(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise ValueError(f"colour augmentation needs a uint8 image, got {img.dtype}")
    if img.ndim == 2:
        return img[:, :, None]
    if img.ndim != 3:
        raise ValueError(f"expected an (H, W[, C]) image, got shape {img.shape}")
    return img


def salt_and_pepper(img: np.ndarray, rng: np.random.Generator, p: float = 0.05) -> np.ndarray:
    """imgaug ``SaltAndPepper(p)``: each pixel with probability p becomes one grey value
    ``255 * Beta(0.5, 0.5)`` (the same value in all channels; mostly near 0 or 255)."""
    img = _as_hwc(img)
    mask = rng.random(img.shape[:2]) < p
    out = img.copy()
    n = int(mask.sum())
    if n:
        values = np.clip(np.rint(255.0 * rng.beta(0.5, 0.5, size=n)), 0, 255).astype(np.uint8)
        out[mask] = values[:, None]
    return out


def motion_blur_kernel(k: int, angle_deg: float, direction: float) -> np.ndarray:
    """imgaug ``MotionBlur``'s kernel: a vertical line of k weights ``linspace((d + 1) / 2,
    1 - (d + 1) / 2)``, rotated by ``angle_deg`` about the kernel centre (bilinear), normalised
    to sum 1.  Returns (k, k) float32."""
    dn = (direction + 1.0) / 2.0
    m = np.zeros((k, k), np.float32)
    m[:, k // 2] = np.linspace(dn, 1.0 - dn, num=k)
    c = (k - 1) / 2.0
    # The angle is drawn uniformly over the circle, so the rotation's sense does not matter.
    rot = cv2.getRotationMatrix2D((c, c), angle_deg, 1.0)
    m = cv2.warpAffine(m, rot, (k, k), flags=cv2.INTER_LINEAR, borderValue=0)
    s = float(m.sum())
    if not s > 0:  # only for k = 1 with direction +-1: fall back to the identity kernel
        m = np.zeros((k, k), np.float32)
        m[k // 2, k // 2] = 1.0
        s = 1.0
    return m / s


def motion_blur(img: np.ndarray, rng: np.random.Generator, k: int = 5) -> np.ndarray:
    """imgaug ``MotionBlur(k)``: angle ~ U[0, 360), direction ~ U[-1, 1]; a line-kernel
    convolution (reflect-101 border)."""
    img = _as_hwc(img)
    kernel = motion_blur_kernel(k, rng.uniform(0.0, 360.0), rng.uniform(-1.0, 1.0))
    out = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT_101)
    return out.reshape(img.shape)


def coarse_dropout_mask(shape_hw: tuple[int, int], rng: np.random.Generator, p: float = 0.1,
                        size_percent: float = 0.05, min_size: int = 3,
                        frame: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """imgaug ``CoarseDropout``'s mask: a (max(int(H * size_percent), min_size),
    max(int(W * size_percent), min_size)) grid of cells, each dropped with probability p,
    upscaled to (H, W) by nearest neighbour.  Returns (H, W) bool, True = dropped.

    ``frame = (x0, y0, W, H)``: the (h, w) image is the window at (x0, y0) of a W x H image.  The
    grid is then the full image's (its cells cover the same pixels as there) and only the cells
    the window meets are drawn, so the mask is distributed as the full image's mask cut to the
    window.  OpenCV's nearest upscaling reads cell ``floor(x * ws / W)`` for pixel x.
    """
    h, w = shape_hw
    if frame is None:
        hs, ws = max(int(h * size_percent), min_size), max(int(w * size_percent), min_size)
        cells = (rng.random((hs, ws)) < p).astype(np.uint8)
        return cv2.resize(cells, (w, h), interpolation=cv2.INTER_NEAREST) > 0
    x0, y0, W, H = (int(v) for v in frame)
    hs, ws = max(int(H * size_percent), min_size), max(int(W * size_percent), min_size)
    cx = np.minimum(((np.arange(x0, x0 + w) * ws) // W), ws - 1)
    cy = np.minimum(((np.arange(y0, y0 + h) * hs) // H), hs - 1)
    cells = rng.random((int(cy[-1] - cy[0]) + 1, int(cx[-1] - cx[0]) + 1)) < p
    return cells[(cy - cy[0])[:, None], (cx - cx[0])[None, :]]


def coarse_dropout(img: np.ndarray, rng: np.random.Generator, p: float = 0.1,
                   size_percent: float = 0.05,
                   frame: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """imgaug ``CoarseDropout(p, size_percent)`` (per_channel=False): dropped cells become 0
    (``frame``: see :func:`coarse_dropout_mask`)."""
    img = _as_hwc(img)
    out = img.copy()
    out[coarse_dropout_mask(img.shape[:2], rng, p, size_percent, frame=frame)] = 0
    return out


def gaussian_blur(img: np.ndarray, rng: np.random.Generator, sigma=(0.0, 1.0)) -> np.ndarray:
    """imgaug ``GaussianBlur(sigma)``: sigma ~ U[sigma) once per image; kernel side
    max(int(3.3 sigma), 5) made odd; no-op below sigma 1e-3."""
    img = _as_hwc(img)
    s = rng.uniform(sigma[0], sigma[1])
    if s < 1e-3:
        return img.copy()
    ksize = max(int(3.3 * s), 5)
    ksize += 1 - ksize % 2
    out = cv2.GaussianBlur(img, (ksize, ksize), sigmaX=s, sigmaY=s,
                           borderType=cv2.BORDER_REFLECT_101)
    return out.reshape(img.shape)


def add(img: np.ndarray, rng: np.random.Generator, value=(-20, 20),
        per_channel: float = 0.3) -> np.ndarray:
    """imgaug ``Add(value, per_channel)``: an integer v ~ U{lo..hi} (inclusive) added, clipped."""
    img = _as_hwc(img)
    c = img.shape[2]
    v = _channel_values(rng, lambda n: rng.integers(value[0], value[1] + 1, size=n),
                        per_channel, c)
    return _apply_tables(img, np.arange(256.0)[None, :] + v[:, None])


def invert(img: np.ndarray, rng: np.random.Generator, p: float = 0.2,
           per_channel: float = 1.0) -> np.ndarray:
    """imgaug ``Invert(p, per_channel)``: v -> 255 - v, each channel (per_channel) or the whole
    image decided with probability p."""
    img = _as_hwc(img)
    c = img.shape[2]
    flip = _channel_values(rng, lambda n: rng.random(n) < p, per_channel, c)
    if not flip.any():
        return img.copy()
    ramp = np.arange(256.0)
    return _apply_tables(img, np.where(flip[:, None], 255.0 - ramp, ramp))


def multiply(img: np.ndarray, rng: np.random.Generator, mul=(0.7, 1.4),
             per_channel: float = 0.0) -> np.ndarray:
    """imgaug ``Multiply(mul, per_channel)``: f ~ U[mul); v -> trunc(clip(v * f))."""
    img = _as_hwc(img)
    c = img.shape[2]
    f = _channel_values(rng, lambda n: rng.uniform(mul[0], mul[1], size=n), per_channel, c)
    return _apply_tables(img, np.arange(256.0)[None, :] * f[:, None])


CONTRAST_CENTER = 127  # imgaug's LinearContrast centre for uint8: int(127.5)


def linear_contrast(img: np.ndarray, rng: np.random.Generator, alpha=(0.5, 2.0),
                    per_channel: float = 0.3) -> np.ndarray:
    """imgaug ``ContrastNormalization``/``LinearContrast``: a ~ U[alpha);
    v -> trunc(clip(127 + a * (v - 127)))."""
    img = _as_hwc(img)
    c = img.shape[2]
    a = _channel_values(rng, lambda n: rng.uniform(alpha[0], alpha[1], size=n), per_channel, c)
    ramp = np.arange(256.0)[None, :]
    return _apply_tables(img, CONTRAST_CENTER + a[:, None] * (ramp - CONTRAST_CENTER))


@dataclasses.dataclass(frozen=True)
class ColorParams:
    """The official colour augmentation's parameters (the reference's imgaug ``Sequential``), one
    table for the host ops (:data:`COLOR_STEPS`) and the device ops (``training.color``)."""

    p_all: float = 0.8  # the whole sequence runs with this probability
    # each step's probability, in the official order (see COLOR_STEPS)
    step_p: tuple[float, ...] = (0.3, 0.2, 0.4, 0.5, 0.5, 0.4, 0.5, 0.5, 0.5)
    salt_p: float = 0.05  # SaltAndPepper(0.05)
    motion_k: int = 5  # MotionBlur(k=5)
    dropout_p: float = 0.1  # CoarseDropout(p=0.1, size_percent=0.05)
    dropout_size: float = 0.05
    blur_sigma: tuple[float, float] = (0.0, 1.0)  # GaussianBlur((0, 1))
    add: tuple[int, int] = (-20, 20)  # Add((-20, 20), per_channel=0.3)
    add_per_channel: float = 0.3
    invert_p: float = 0.2  # Invert(0.2, per_channel=True)
    invert_per_channel: float = 1.0
    multiply: tuple[float, float] = (0.7, 1.4)  # Multiply((0.7, 1.4), per_channel=0.8), then 0.0
    multiply_per_channel: tuple[float, float] = (0.8, 0.0)
    contrast: tuple[float, float] = (0.5, 2.0)  # LinearContrast((0.5, 2.0), per_channel=0.3)
    contrast_per_channel: float = 0.3


OFFICIAL_COLOR = ColorParams()
_C = OFFICIAL_COLOR

# (probability, op) in the official fixed order; ops take (img, rng, frame).
COLOR_STEPS = tuple(zip(_C.step_p, (
    lambda im, r, f: salt_and_pepper(im, r, _C.salt_p),
    lambda im, r, f: motion_blur(im, r, _C.motion_k),
    lambda im, r, f: coarse_dropout(im, r, _C.dropout_p, _C.dropout_size, frame=f),
    lambda im, r, f: gaussian_blur(im, r, _C.blur_sigma),
    lambda im, r, f: add(im, r, _C.add, per_channel=_C.add_per_channel),
    lambda im, r, f: invert(im, r, _C.invert_p, per_channel=_C.invert_per_channel),
    lambda im, r, f: multiply(im, r, _C.multiply, per_channel=_C.multiply_per_channel[0]),
    lambda im, r, f: multiply(im, r, _C.multiply, per_channel=_C.multiply_per_channel[1]),
    lambda im, r, f: linear_contrast(im, r, _C.contrast, per_channel=_C.contrast_per_channel),
)))


def color_augment(img_rgb_uint8: np.ndarray, rng: np.random.Generator,
                  p: float = OFFICIAL_COLOR.p_all,
                  frame: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The reference's colour augmentation on the full image (before cropping).

    With probability ``p`` the sequence of :data:`COLOR_STEPS` runs, each step with its own
    probability, in the fixed order SaltAndPepper, MotionBlur, CoarseDropout, GaussianBlur, Add,
    Invert, Multiply (per channel 0.8), Multiply, LinearContrast.

    On a window of the image (``frame = (x0, y0, W, H)``, an instance record's element) the
    result is distributed as the full image's augmentation cut to the window, except within the
    blurs' reach (4 px) of a window edge that is not an image edge, where the blurs reflect at
    the window: the records keep :data:`zebrajax.data.records.MARGIN` pixels beyond any crop for
    that.  The per-pixel and per-channel ops are the same; CoarseDropout keeps the full image's
    grid (:func:`coarse_dropout_mask`); the rng draws fewer numbers (salt and pepper and the
    dropout cells for the window only), so a sample differs from the full image's for the same
    seed, not in distribution.

    Args:
      img_rgb_uint8: (H, W, C) uint8.
      rng: the sample's generator.
      frame: None (a full image) or the window's (x0, y0) and the full image's (W, H).

    Returns:
      (H, W, C) uint8 (a new array; the input is not modified).
    """
    img = np.asarray(img_rgb_uint8)
    shape = img.shape
    out = _as_hwc(img)
    if rng.random() >= p:
        return img.copy()
    for prob, op in COLOR_STEPS:
        if rng.random() < prob:
            out = op(out, rng, frame)
    return np.ascontiguousarray(out).reshape(shape)


# --------------------------------------------------------------------------------------------
# The strong colour augmentation of GDRNPP / CosyPose ("AugCosyAAEGray"), PIL semantics for the
# ImageEnhance ops (imgaug's ``pillike`` runs PIL itself).
# --------------------------------------------------------------------------------------------


def _blend(degenerate: np.ndarray, img: np.ndarray, factor: float) -> np.ndarray:
    """PIL's ``Image.blend(degenerate, img, factor)``: degenerate + factor x (img - degenerate),
    clipped to [0, 255] and truncated (any factor >= 0: > 1 extrapolates)."""
    d = degenerate.astype(np.float32)
    out = d + np.float32(factor) * (img.astype(np.float32) - d)
    return np.clip(out, 0, 255).astype(np.uint8)


def pil_luma(img: np.ndarray) -> np.ndarray:
    """PIL's ``convert("L")`` of an RGB image: (R x 299 + G x 587 + B x 114) / 1000, rounded
    (its fixed-point ITU-R 601-2 transform).  Returns (H, W) uint8."""
    x = img.astype(np.int32)
    return ((x[..., 0] * 19595 + x[..., 1] * 38470 + x[..., 2] * 7471 + 0x8000) >> 16).astype(
        np.uint8)


def enhance_brightness(img: np.ndarray, factor: float) -> np.ndarray:
    """PIL ``ImageEnhance.Brightness``: a blend with black."""
    img = _as_hwc(img)
    return _blend(np.zeros_like(img), img, factor)


def enhance_color(img: np.ndarray, factor: float) -> np.ndarray:
    """PIL ``ImageEnhance.Color`` (saturation): a blend with the image's grey version."""
    img = _as_hwc(img)
    if img.shape[2] != 3:
        return img.copy()
    return _blend(np.repeat(pil_luma(img)[..., None], 3, axis=2), img, factor)


def enhance_contrast(img: np.ndarray, factor: float) -> np.ndarray:
    """PIL ``ImageEnhance.Contrast``: a blend with a flat image at the mean grey level (its
    ``int(mean + 0.5)``)."""
    img = _as_hwc(img)
    grey = pil_luma(img) if img.shape[2] == 3 else img[..., 0]
    mean = int(float(grey.mean()) + 0.5)
    return _blend(np.full_like(img, mean), img, factor)


_SMOOTH = np.array([[1, 1, 1], [1, 5, 1], [1, 1, 1]], np.float32) / 13.0  # PIL's SMOOTH


def enhance_sharpness(img: np.ndarray, factor: float) -> np.ndarray:
    """PIL ``ImageEnhance.Sharpness``: a blend with ``filter(SMOOTH)`` (3x3, centre 5, /13; the
    one-pixel border is left unfiltered, as PIL does); factor > 1 sharpens."""
    img = _as_hwc(img)
    smooth = np.clip(cv2.filter2D(img.astype(np.float32), -1, _SMOOTH) + 0.5, 0, 255)
    smooth = smooth.reshape(img.shape).astype(np.uint8)
    smooth[0], smooth[-1], smooth[:, 0], smooth[:, -1] = img[0], img[-1], img[:, 0], img[:, -1]
    return _blend(smooth, img, factor)


def grayscale(img: np.ndarray, alpha: float) -> np.ndarray:
    """imgaug ``Grayscale(alpha)``: (1 - alpha) x img + alpha x its grey (OpenCV's luminance),
    rounded."""
    img = _as_hwc(img)
    if img.shape[2] != 3:
        return img.copy()
    grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)[..., None]
    out = (1.0 - alpha) * img.astype(np.float32) + alpha * grey.astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def additive_gaussian_noise(img: np.ndarray, rng: np.random.Generator,
                            scale: float = 10.0) -> np.ndarray:
    """imgaug ``AdditiveGaussianNoise(scale, per_channel=True)``: N(0, scale) per pixel and
    channel, rounded and clipped."""
    img = _as_hwc(img)
    out = img.astype(np.float32) + rng.normal(0.0, scale, img.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class StrongParams:
    """GDRNPP's ``AugCosyAAEGray`` (CosyPose's augmentation with AAE's ops and grayscale): every
    step ``Sometimes(p, op)``, the steps in a random order per image, the whole sequence run
    with probability ``p_all``."""

    p_all: float = 0.8
    dropout: tuple[float, float, float] = (0.5, 0.2, 0.05)  # Sometimes(0.5, CoarseDropout(...))
    blur: tuple[float, float, float] = (0.4, 0.0, 3.0)  # Sometimes(0.4, GaussianBlur((0, 3)))
    sharpness: tuple[float, float, float] = (0.3, 0.0, 50.0)  # pillike.EnhanceSharpness
    contrast: tuple[float, float, float] = (0.3, 0.2, 50.0)  # pillike.EnhanceContrast
    brightness: tuple[float, float, float] = (0.5, 0.1, 6.0)  # pillike.EnhanceBrightness
    color: tuple[float, float, float] = (0.3, 0.0, 20.0)  # pillike.EnhanceColor
    add: tuple[float, int, int, float] = (0.5, -25, 25, 0.3)  # Add((-25, 25), per_channel=0.3)
    invert: tuple[float, float] = (0.3, 0.2)  # Sometimes(0.3, Invert(0.2, per_channel=True))
    multiply_pc: tuple[float, float, float, float] = (0.5, 0.6, 1.4, 0.5)  # Multiply, pc 0.5
    multiply: tuple[float, float, float] = (0.5, 0.6, 1.4)  # Multiply((0.6, 1.4))
    noise: tuple[float, float] = (0.1, 10.0)  # Sometimes(0.1, AdditiveGaussianNoise(10, pc))
    linear_contrast: tuple[float, float, float, float] = (0.5, 0.5, 2.2, 0.3)
    grayscale: tuple[float, float, float] = (0.5, 0.0, 1.0)  # Grayscale(alpha=(0, 1))


STRONG_COLOR = StrongParams()
_S = STRONG_COLOR

# (probability, op) of the strong sequence; ops take (img, rng, frame).  Shuffled per image.
STRONG_STEPS = (
    (_S.dropout[0], lambda im, r, f: coarse_dropout(im, r, _S.dropout[1], _S.dropout[2], frame=f)),
    (_S.blur[0], lambda im, r, f: gaussian_blur(im, r, _S.blur[1:])),
    (_S.sharpness[0], lambda im, r, f: enhance_sharpness(im, r.uniform(*_S.sharpness[1:]))),
    (_S.contrast[0], lambda im, r, f: enhance_contrast(im, r.uniform(*_S.contrast[1:]))),
    (_S.brightness[0], lambda im, r, f: enhance_brightness(im, r.uniform(*_S.brightness[1:]))),
    (_S.color[0], lambda im, r, f: enhance_color(im, r.uniform(*_S.color[1:]))),
    (_S.add[0], lambda im, r, f: add(im, r, _S.add[1:3], per_channel=_S.add[3])),
    (_S.invert[0], lambda im, r, f: invert(im, r, _S.invert[1], per_channel=1.0)),
    (_S.multiply_pc[0], lambda im, r, f: multiply(im, r, _S.multiply_pc[1:3],
                                                  per_channel=_S.multiply_pc[3])),
    (_S.multiply[0], lambda im, r, f: multiply(im, r, _S.multiply[1:], per_channel=0.0)),
    (_S.noise[0], lambda im, r, f: additive_gaussian_noise(im, r, _S.noise[1])),
    (_S.linear_contrast[0], lambda im, r, f: linear_contrast(
        im, r, _S.linear_contrast[1:3], per_channel=_S.linear_contrast[3])),
    (_S.grayscale[0], lambda im, r, f: grayscale(im, r.uniform(*_S.grayscale[1:]))),
)


def strong_augment(img_rgb_uint8: np.ndarray, rng: np.random.Generator,
                   p: float = STRONG_COLOR.p_all,
                   frame: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """GDRNPP's strong colour augmentation (:class:`StrongParams`) on the full image, as
    :func:`color_augment` takes it (the same ``frame`` for a record's window; GaussianBlur's
    sigma up to 3 reaches 9 px, past :data:`zebrajax.data.records.MARGIN`, so a window's blur
    near its inner edges reflects there).  Returns a new (H, W, C) uint8 array."""
    img = np.asarray(img_rgb_uint8)
    shape = img.shape
    out = _as_hwc(img)
    if rng.random() >= p:
        return img.copy()
    for i in rng.permutation(len(STRONG_STEPS)):
        prob, op = STRONG_STEPS[int(i)]
        if rng.random() < prob:
            out = op(out, rng, frame)
    return np.ascontiguousarray(out).reshape(shape)


"""Per-sample NumPy/OpenCV transforms: zoom-in boxes, crops as affine matrices, colour augmentation.

Pixel convention (``zebrapose-reference.md`` §10, OpenCV): pixel ``i`` has its centre at the
coordinate ``i`` and covers ``[i - 0.5, i + 0.5)``; an image of width ``W`` spans
``[-0.5, W - 0.5]``.  A crop is one float affine matrix ``A`` (2, 3) that maps full-image pixel
coordinates to crop pixel coordinates, ``(u, v) = A @ (x, y, 1)``.  Images and labels are warped
with exactly that ``A`` (:func:`warp_image`, :func:`warp_labels`) and network outputs go back to the
full image with :func:`invert_affine`; no box is int-truncated anywhere (unlike the official code,
``zebrapose-reference.md`` §4.3).

Boxes: BOP boxes are ``[x, y, w, h]`` with ``w = x_max - x_min`` (the toolkit's ``calc_2d_bbox``),
so ``x + w / 2`` is the centre of the extreme pixels' centres.  Crop boxes are ``(cx, cy, w, h)``
float px.

Colour augmentation: :func:`color_augment` is the reference's imgaug sequence (§4.4) rebuilt in
NumPy/OpenCV, one small function per operation.  Each operation takes the rng as an argument; no
global RNG is used.

Grain transforms: :class:`TrainTransform` (a ``RandomMap``) and :class:`EvalTransform` (a ``Map``)
turn a raw sample of :class:`zebrajax.data.BopSource` into a network sample.  This module imports
no jax and no other zebrajax module.
"""

from __future__ import annotations

import math

import cv2
import grain
import numpy as np

CROP_METHODS = ("crop_square_resize", "crop_resize")

# --------------------------------------------------------------------------------------------
# Boxes.
# --------------------------------------------------------------------------------------------


def _check_bbox(bbox_xywh) -> tuple[float, float, float, float]:
    """A BOP box -> (cx, cy, w, h) floats: the centre x + w/2, y + h/2, and the size, where w = 0
    or h = 0 (one pixel wide or high: BOP's w is x_max - x_min) counts as 1 px.  Negative sizes
    (BOP's [-1, -1, -1, -1] = empty) are errors."""
    b = np.asarray(bbox_xywh, dtype=np.float64).reshape(-1)
    if b.size != 4 or not np.all(np.isfinite(b)):
        raise ValueError(f"a box must be 4 finite numbers [x, y, w, h], got {bbox_xywh!r}")
    if b[2] < 0 or b[3] < 0:
        raise ValueError(f"box {b.tolist()} has a negative width or height (an empty BOP box?)")
    x, y, w, h = (float(v) for v in b)
    return x + 0.5 * w, y + 0.5 * h, max(w, 1.0), max(h, 1.0)


def pad_box(bbox_xywh, padding: float = 1.5) -> tuple[float, float, float, float]:
    """The test-time crop box (the official ``padding_Bbox`` without int truncation).

    Args:
      bbox_xywh: BOP box [x, y, w, h] px (w = x_max - x_min).
      padding: size factor.

    Returns:
      (cx, cy, w, h) float px: centre (x + w/2, y + h/2), size (w * padding, h * padding).
    """
    cx, cy, w, h = _check_bbox(bbox_xywh)
    return (cx, cy, w * padding, h * padding)


def zoom_in_box(bbox_xywh, rng: np.random.Generator, scale=(0.75, 1.25), shift: float = 0.25,
                padding: float = 1.5) -> tuple[float, float, float, float]:
    """CDPN dynamic zoom-in (the official ``aug_Bbox``, floats, with an explicit rng).

    s ~ U[scale] (one value for both axes, so the aspect ratio is kept), (sx, sy) ~ U[-shift,
    shift]^2; centre = c + (sx * w, sy * h), size = (w * s * padding, h * s * padding).

    Args:
      bbox_xywh: BOP box [x, y, w, h] px.
      rng: the sample's generator (three draws: s, sx, sy).

    Returns:
      (cx, cy, w, h) float px.
    """
    cx, cy, w, h = _check_bbox(bbox_xywh)
    s = float(rng.uniform(scale[0], scale[1]))
    sx, sy = (float(v) for v in rng.uniform(-shift, shift, size=2))
    return (cx + sx * w, cy + sy * h, w * s * padding, h * s * padding)


# --------------------------------------------------------------------------------------------
# Crops as affine matrices.
# --------------------------------------------------------------------------------------------


def crop_affine(box_cxcywh, out_size: int, method: str = "crop_square_resize",
                image_size: tuple[int, int] | None = None) -> np.ndarray:
    """The affine map from full-image pixels to the pixels of an ``out_size`` x ``out_size`` crop.

    Both sides use OpenCV pixel centres (pixel i at coordinate i).  For a crop window with left
    edge ``x0`` and width ``Sx`` (source px), output pixel j's centre comes from
    ``x = x0 + (j + 0.5) * Sx / out_size``, i.e. ``u = (x - x0) * out_size / Sx - 0.5``; same in y.

    Methods:
      - ``crop_square_resize`` (BOP configs): the window is the square of side S = max(w, h) centred
        on the box; what lies outside the image reads as zero padding.  ``image_size`` is unused.
      - ``crop_resize`` (paper configs): the (w, h) box is first clipped to the image
        [-0.5, W - 0.5] x [-0.5, H - 0.5], then stretched to the square (separate x and y scales, so
        the aspect ratio is distorted).  Needs ``image_size``.

    Args:
      box_cxcywh: (cx, cy, w, h) float px.
      out_size: side of the crop, px.
      method: one of :data:`CROP_METHODS`.
      image_size: (W, H) of the full image, px.

    Returns:
      A: (2, 3) float64, ``(u, v) = A @ (x, y, 1)``.
    """
    cx, cy, w, h = (float(v) for v in np.asarray(box_cxcywh, dtype=np.float64).reshape(4))
    if not (w > 0 and h > 0) or not all(math.isfinite(v) for v in (cx, cy, w, h)):
        raise ValueError(f"crop box (cx, cy, w, h) = {(cx, cy, w, h)} must be finite with w, h > 0")
    if int(out_size) != out_size or out_size <= 0:
        raise ValueError(f"out_size must be a positive integer, got {out_size!r}")
    if method == "crop_square_resize":
        side = max(w, h)
        x0, y0, sx, sy = cx - 0.5 * side, cy - 0.5 * side, side, side
    elif method == "crop_resize":
        if image_size is None:
            raise ValueError("crop_resize needs image_size=(W, H) to clip the box to the image")
        width, height = image_size
        x0, x1 = max(cx - 0.5 * w, -0.5), min(cx + 0.5 * w, width - 0.5)
        y0, y1 = max(cy - 0.5 * h, -0.5), min(cy + 0.5 * h, height - 0.5)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"crop box (cx, cy, w, h) = {(cx, cy, w, h)} lies outside the "
                             f"{width}x{height} image")
        sx, sy = x1 - x0, y1 - y0
    else:
        raise ValueError(f"unknown crop method {method!r}; expected one of {CROP_METHODS}")
    kx, ky = out_size / sx, out_size / sy
    return np.array([[kx, 0.0, -x0 * kx - 0.5], [0.0, ky, -y0 * ky - 0.5]], dtype=np.float64)


def invert_affine(A: np.ndarray) -> np.ndarray:
    """The inverse of a (2, 3) affine map, as a (2, 3) float64 matrix (crop -> full image)."""
    A = np.asarray(A, dtype=np.float64)
    if A.shape != (2, 3):
        raise ValueError(f"an affine matrix must be (2, 3), got {A.shape}")
    M = np.vstack([A, [0.0, 0.0, 1.0]])
    return np.linalg.inv(M)[:2]


def apply_affine(A: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (..., 2) points (x, y) px with a (2, 3) affine matrix; returns (..., 2) float64."""
    A = np.asarray(A, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ A[:, :2].T + A[:, 2]


def scale_affine(factor: float) -> np.ndarray:
    """The (2, 3) map between two crops of the same window whose sides differ by ``factor``.

    With pixel centres at integers, a pixel u of an N-map and a pixel u' of an (N * factor)-map
    see the same point when ``u' + 0.5 = factor * (u + 0.5)``; so
    ``crop_affine(box, N * f) = compose(scale_affine(f), crop_affine(box, N))``.
    """
    f = float(factor)
    return np.array([[f, 0.0, 0.5 * f - 0.5], [0.0, f, 0.5 * f - 0.5]], dtype=np.float64)


def compose_affine(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A o B: first B, then A; both (2, 3)."""
    A3 = np.vstack([np.asarray(A, np.float64), [0, 0, 1]])
    B3 = np.vstack([np.asarray(B, np.float64), [0, 0, 1]])
    return (A3 @ B3)[:2]


# --------------------------------------------------------------------------------------------
# Warps.  cv2.warpAffine without WARP_INVERSE_MAP inverts M and samples
# dst(x, y) = src(M^-1 (x, y)), with integer pixel centres on both sides: that is exactly our
# convention, so A is passed unchanged.  INTER_NEAREST picks the source pixel nearest to
# M^-1 (x, y) (OpenCV evaluates the coordinates in fixed point at 1/1024 px, so at an exact tie
# either neighbour may be chosen).
# --------------------------------------------------------------------------------------------


def warp_image(img: np.ndarray, A: np.ndarray, out_size: int) -> np.ndarray:
    """Bilinear crop: (H, W[, C]) -> (out_size, out_size[, C]), same dtype, 0 outside the image."""
    return cv2.warpAffine(np.ascontiguousarray(img), np.asarray(A, np.float64),
                          (int(out_size), int(out_size)), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def warp_labels(labels: np.ndarray, A: np.ndarray, out_size: int, fill=0) -> np.ndarray:
    """Nearest-neighbour crop of an (H, W) label image; outside the image reads ``fill``.

    Any dtype of 1 to 8 bytes (bool, uint8, int32 code maps, ...): the labels are viewed as their
    raw bytes, an (H, W, itemsize) uint8 image, and warped in groups of at most 4 channels.  Nearest
    sampling reads every byte of a pixel from the same source pixel, so each output value is exactly
    an input value or ``fill`` (OpenCV's warpAffine has no bilinear int32 and, across versions, not
    all int types for every flag; uint8 works everywhere).

    Returns:
      (out_size, out_size) array of the input dtype.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be (H, W), got shape {labels.shape}")
    dtype = labels.dtype
    if dtype.itemsize > 8:
        raise ValueError(f"unsupported label dtype {dtype}")
    n = dtype.itemsize
    h, w = labels.shape
    raw = np.ascontiguousarray(labels).view(np.uint8).reshape(h, w, n)
    fill_bytes = np.asarray(fill, dtype=dtype).reshape(1).view(np.uint8)
    out = np.empty((int(out_size), int(out_size), n), np.uint8)
    A = np.asarray(A, np.float64)
    for c0 in range(0, n, 4):
        c1 = min(c0 + 4, n)
        border = tuple(int(v) for v in fill_bytes[c0:c1]) + (0,) * (4 - (c1 - c0))
        part = cv2.warpAffine(np.ascontiguousarray(raw[:, :, c0:c1]), A, (int(out_size),) * 2,
                              flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=border)
        out[:, :, c0:c1] = part.reshape(out_size, out_size, c1 - c0)
    return out.view(dtype).reshape(out_size, out_size)


# --------------------------------------------------------------------------------------------
# Colour augmentation (zebrapose-reference.md §4.4; imgaug semantics for uint8).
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
                        size_percent: float = 0.05, min_size: int = 3) -> np.ndarray:
    """imgaug ``CoarseDropout``'s mask: a (max(int(H * size_percent), min_size),
    max(int(W * size_percent), min_size)) grid of cells, each dropped with probability p,
    upscaled to (H, W) by nearest neighbour.  Returns (H, W) bool, True = dropped."""
    h, w = shape_hw
    hs, ws = max(int(h * size_percent), min_size), max(int(w * size_percent), min_size)
    cells = (rng.random((hs, ws)) < p).astype(np.uint8)
    return cv2.resize(cells, (w, h), interpolation=cv2.INTER_NEAREST) > 0


def coarse_dropout(img: np.ndarray, rng: np.random.Generator, p: float = 0.1,
                   size_percent: float = 0.05) -> np.ndarray:
    """imgaug ``CoarseDropout(p, size_percent)`` (per_channel=False): dropped cells become 0."""
    img = _as_hwc(img)
    out = img.copy()
    out[coarse_dropout_mask(img.shape[:2], rng, p, size_percent)] = 0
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


# (probability, op) in the reference's fixed order (§4.4); ops take (img, rng).
COLOR_STEPS = (
    (0.3, lambda im, r: salt_and_pepper(im, r, 0.05)),
    (0.2, lambda im, r: motion_blur(im, r, 5)),
    (0.4, lambda im, r: coarse_dropout(im, r, 0.1, 0.05)),
    (0.5, lambda im, r: gaussian_blur(im, r, (0.0, 1.0))),
    (0.5, lambda im, r: add(im, r, (-20, 20), per_channel=0.3)),
    (0.4, lambda im, r: invert(im, r, 0.2, per_channel=1.0)),
    (0.5, lambda im, r: multiply(im, r, (0.7, 1.4), per_channel=0.8)),
    (0.5, lambda im, r: multiply(im, r, (0.7, 1.4), per_channel=0.0)),
    (0.5, lambda im, r: linear_contrast(im, r, (0.5, 2.0), per_channel=0.3)),
)


def color_augment(img_rgb_uint8: np.ndarray, rng: np.random.Generator,
                  p: float = 0.8) -> np.ndarray:
    """The reference's colour augmentation on the full image (before cropping).

    With probability ``p`` the sequence of :data:`COLOR_STEPS` runs, each step with its own
    probability, in the fixed order SaltAndPepper, MotionBlur, CoarseDropout, GaussianBlur, Add,
    Invert, Multiply (per channel 0.8), Multiply, LinearContrast.

    Args:
      img_rgb_uint8: (H, W, C) uint8.
      rng: the sample's generator.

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
            out = op(out, rng)
    return np.ascontiguousarray(out).reshape(shape)


# --------------------------------------------------------------------------------------------
# Grain transforms.
# --------------------------------------------------------------------------------------------

# Raw label field -> (output key, fill outside the image, output dtype).
_LABEL_FIELDS = (
    ("mask_visib", "mask", 0, np.uint8),
    ("mask", "full_mask", 0, np.uint8),
    ("code_map", "codes", -1, np.int32),
)
_PASS_THROUGH = ("scene_id", "im_id", "gt_id", "index")


def crop_affines(box, input_size: int, method: str, image_size) -> tuple[np.ndarray, np.ndarray]:
    """The affines of one crop: full image -> the S x S input and -> the S/2 x S/2 output map."""
    return (crop_affine(box, input_size, method, image_size),
            crop_affine(box, input_size // 2, method, image_size))


def crop_sample(element: dict, box, input_size: int, method: str) -> dict:
    """Crop one raw sample with the box ``(cx, cy, w, h)``.

    The image is warped to ``input_size`` (S) bilinearly, the labels present in ``element``
    (``mask_visib`` -> "mask", ``mask`` -> "full_mask", ``code_map`` -> "codes") to the output size
    s = S / 2 with nearest sampling.  ``"crop"`` is the affine from the full image to the s x s
    OUTPUT map; the input crop's affine is ``compose_affine(scale_affine(2), crop)``
    (u_in + 0.5 = 2 (u_out + 0.5), see :func:`scale_affine`).

    Returns:
      dict: image (S, S, 3) uint8 RGB; mask, full_mask (s, s) uint8 0/1; codes (s, s) int32
      (-1 = background); crop (2, 3) float32; K, R (3, 3) float32; t (3,) float32 mm; obj_id
      int32; bbox (4,) float32 (cx, cy, w, h) px, the box before any clipping (``crop_resize``
      clips it to the image inside ``crop``: map points with ``crop``, never with ``bbox``);
      scene_id, im_id, gt_id, index int32 when the element has them.
    """
    if input_size % 2:
        raise ValueError(f"input_size must be even (outputs are input_size / 2), got {input_size}")
    img = element["image"]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    h, w = img.shape[:2]
    out_size = input_size // 2
    a_in, a_out = crop_affines(box, input_size, method, (w, h))
    sample = {"image": warp_image(img, a_in, input_size)}
    for key, out_key, fill, dtype in _LABEL_FIELDS:
        if key in element:
            lab = np.asarray(element[key])
            if lab.shape != (h, w):
                raise ValueError(f"{key} has shape {lab.shape}, the image is {(h, w)}")
            sample[out_key] = warp_labels(lab.astype(dtype, copy=False), a_out, out_size,
                                          fill).astype(dtype, copy=False)
    sample["crop"] = a_out.astype(np.float32)
    sample["K"] = np.asarray(element["K"], np.float32).reshape(3, 3)
    sample["R"] = np.asarray(element["R"], np.float32).reshape(3, 3)
    sample["t"] = np.asarray(element["t"], np.float32).reshape(3)
    sample["obj_id"] = np.int32(element["obj_id"])
    sample["bbox"] = np.asarray(box, np.float32).reshape(4)
    for key in _PASS_THROUGH:
        if key in element:
            sample[key] = np.int32(element[key])  # int32: what jax keeps without x64
    return sample


def _check_options(input_size: int, method: str) -> None:
    if method not in CROP_METHODS:
        raise ValueError(f"unknown crop method {method!r}; expected one of {CROP_METHODS}")
    if int(input_size) != input_size or input_size <= 0 or input_size % 2:
        raise ValueError(f"input_size must be a positive even integer, got {input_size!r}")


class TrainTransform(grain.transforms.RandomMap):
    """Raw :class:`zebrajax.data.BopSource` sample -> training sample (see :func:`crop_sample`).

    Steps, with the sample's rng: colour augmentation of the full image (``augment_color``, p 0.8)
    -> zoom-in box around ``bbox_visib`` (``zoom_in``; else :func:`pad_box`) -> crops.  The rng is
    used in that order, so a sample is a pure function of the element and the rng's seed.

    Output "crop" is the affine from the full image to the 128 (``input_size / 2``) OUTPUT map, the
    frame of the labels and of the network's predictions; the 256 input image's affine is
    ``compose_affine(scale_affine(2), crop)``, i.e. u_in = 2 u_out + 0.5 (pixel centres).
    """

    def __init__(self, input_size: int = 256, method: str = "crop_square_resize",
                 padding: float = 1.5, augment_color: bool = True, zoom_in: bool = True,
                 color_p: float = 0.8, zoom_scale: tuple[float, float] = (0.75, 1.25),
                 zoom_shift: float = 0.25):
        _check_options(input_size, method)
        if not (0 < zoom_scale[0] <= zoom_scale[1]) or not zoom_shift >= 0:
            raise ValueError(f"zoom_scale must be 0 < lo <= hi and zoom_shift >= 0, got "
                             f"{zoom_scale}, {zoom_shift}")
        self.zoom_scale = (float(zoom_scale[0]), float(zoom_scale[1]))
        self.zoom_shift = float(zoom_shift)
        self.input_size = int(input_size)
        self.method = method
        self.padding = float(padding)
        self.augment_color = bool(augment_color)
        self.zoom_in = bool(zoom_in)
        self.color_p = float(color_p)

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        for key in ("mask_visib", "mask", "code_map"):
            if key not in element:
                raise KeyError(f"training needs {key!r} in the sample (BopSource with_codes=True, "
                               f"with_masks=True); got keys {sorted(element)}")
        element = dict(element)
        img = element["image"]
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        if self.augment_color:
            img = color_augment(img, rng, self.color_p)
        element["image"] = img
        if self.zoom_in:
            box = zoom_in_box(element["bbox_visib"], rng, self.zoom_scale, self.zoom_shift,
                              padding=self.padding)
        else:
            box = pad_box(element["bbox_visib"], self.padding)
        return crop_sample(element, box, self.input_size, self.method)

    def __repr__(self) -> str:
        return (f"TrainTransform(input_size={self.input_size}, method={self.method!r}, "
                f"padding={self.padding}, augment_color={self.augment_color}, "
                f"zoom_in={self.zoom_in}, zoom_scale={self.zoom_scale}, "
                f"zoom_shift={self.zoom_shift})")


class EvalTransform(grain.transforms.Map):
    """Raw sample -> evaluation sample: :func:`pad_box` around ``element[box_key]``, no
    augmentation, the same outputs as :class:`TrainTransform` (labels only where the sample has
    them)."""

    def __init__(self, input_size: int = 256, method: str = "crop_square_resize",
                 padding: float = 1.5, box_key: str = "bbox_visib"):
        _check_options(input_size, method)
        self.input_size = int(input_size)
        self.method = method
        self.padding = float(padding)
        self.box_key = box_key

    def map(self, element: dict) -> dict:
        box = pad_box(element[self.box_key], self.padding)
        return crop_sample(element, box, self.input_size, self.method)

    def __repr__(self) -> str:
        return (f"EvalTransform(input_size={self.input_size}, method={self.method!r}, "
                f"padding={self.padding}, box_key={self.box_key!r})")

"""Crop geometry: boxes, crops as affine matrices, and the warps that apply them.

Pixel convention (OpenCV): pixel ``i`` has its centre at the coordinate ``i`` and covers
``[i - 0.5, i + 0.5)``; an image of width ``W`` spans ``[-0.5, W - 0.5]``.  A crop is one float
affine matrix ``A`` (2, 3) that maps full-image pixel coordinates to crop pixel coordinates,
``(u, v) = A @ (x, y, 1)``.  Images and labels are warped with exactly that ``A``
(:func:`warp_image`, :func:`warp_labels`) and network outputs go back to the full image with
:func:`invert_affine`; no box is int-truncated anywhere (the official code truncates boxes to
ints, which shifts crops by up to a pixel).

Boxes: BOP boxes are ``[x, y, w, h]`` with ``w = x_max - x_min`` (the toolkit's ``calc_2d_bbox``),
so ``x + w / 2`` is the centre of the extreme pixels' centres.  Crop boxes are ``(cx, cy, w, h)``
float px.  Used by training (:mod:`zebrajax.data.transforms`) and inference
(:mod:`zebrajax.pose.predictor`) alike; imports no jax and no grain.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

CROP_METHODS = ("crop_square_resize", "crop_resize")


def check_method(method: str) -> None:
    """A ValueError naming the choices for an unknown crop method (config ``crop_method``)."""
    if method not in CROP_METHODS:
        raise ValueError(f"unknown crop method {method!r}; expected one of {CROP_METHODS}")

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
        check_method(method)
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


def crop_affines(box, input_size: int, method: str, image_size) -> tuple[np.ndarray, np.ndarray]:
    """The affines of one crop: full image -> the S x S input and -> the S/2 x S/2 output map."""
    return (crop_affine(box, input_size, method, image_size),
            crop_affine(box, input_size // 2, method, image_size))

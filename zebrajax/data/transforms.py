"""Grain transforms: a raw :class:`zebrajax.data.pipeline.BopSource` sample -> a network sample.

:class:`TrainTransform` (a ``RandomMap``: colour augmentation, dynamic zoom-in, crops) and
:class:`EvalTransform` (a ``Map``: the padded box, crops).  Crop geometry is in
:mod:`zebrajax.data.crops`, the colour augmentation in :mod:`zebrajax.data.augment`.
"""

from __future__ import annotations

import grain
import numpy as np

from zebrajax import config
from zebrajax.config import COLOR_AUGMENTATIONS
from zebrajax.data import photos as photos_lib
from zebrajax.data.augment import color_augment, strong_augment
from zebrajax.formats import photos as photo_sources
from zebrajax.data.crops import (check_method, crop_affines, pad_box, warp_image, warp_labels,
                                  zoom_in_box)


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
    full_size, (ox, oy) = _frame(element)
    a_in, a_out = crop_affines(box, input_size, method, full_size)
    # A window's pixel (x, y) is the full image's (x + ox, y + oy): the warps take the crop
    # affine composed with that shift (no-op for a full image).
    w_in, w_out = (_from_window(a, ox, oy) for a in (a_in, a_out))
    sample = {"image": warp_image(img, w_in, input_size)}
    for key, out_key, fill, dtype in _LABEL_FIELDS:
        if key in element:
            lab = np.asarray(element[key])
            if lab.shape != (h, w):
                raise ValueError(f"{key} has shape {lab.shape}, the image is {(h, w)}")
            sample[out_key] = warp_labels(lab.astype(dtype, copy=False), w_out, out_size,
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


def _frame(element: dict) -> tuple[tuple[int, int], tuple[int, int]]:
    """((W, H) of the full image, (x0, y0) of the element's image in it): an element of
    :class:`zebrajax.data.records.RecordSource` holds a window of the image (``origin``,
    ``image_size``), any other the full image."""
    if "origin" in element:
        W, H = (int(v) for v in element["image_size"])
        ox, oy = (int(v) for v in element["origin"])
        h, w = element["image"].shape[:2]
        if not (0 <= ox and 0 <= oy and ox + w <= W and oy + h <= H):
            raise ValueError(f"window at ({ox}, {oy}) of size {w}x{h} exceeds the {W}x{H} image")
        return (W, H), (ox, oy)
    h, w = element["image"].shape[:2]
    return (w, h), (0, 0)


def color_frame(element: dict) -> tuple[int, int, int, int] | None:
    """The ``frame`` of :func:`zebrajax.data.augment.color_augment` for an element: None for a
    full image, (x0, y0, W, H) for a record's window (the full image's dropout grid)."""
    if "origin" not in element:
        return None
    full_size, origin = _frame(element)
    return (*origin, *full_size)


def _from_window(A: np.ndarray, ox: int, oy: int) -> np.ndarray:
    """The affine ``A`` (full image -> crop) applied to window coordinates (x + ox, y + oy)."""
    if not (ox or oy):
        return A
    A = np.array(A, np.float64)
    A[:, 2] += A[:, 0] * ox + A[:, 1] * oy
    return A


def _check_options(input_size: int, method: str) -> None:
    check_method(method)
    if int(input_size) != input_size or input_size <= 0 or input_size % 2:
        raise ValueError(f"input_size must be a positive even integer, got {input_size!r}")


class TrainTransform(grain.transforms.RandomMap):
    """Raw :class:`zebrajax.data.pipeline.BopSource` sample -> training sample
    (see :func:`crop_sample`).

    Steps, with the sample's rng: with probability ``background_p`` everything outside the
    visible mask replaced by a photo (:func:`zebrajax.data.photos.replace_background`) -> colour
    augmentation of the full image (``augment_color``, p 0.8; ``color_kind`` "official" or
    GDRNPP's "strong" one)
    -> zoom-in box around ``bbox_visib`` (``zoom_in``; else :func:`pad_box`) -> crops.  The rng is
    used in that order, so a sample is a pure function of the element and the rng's seed.

    Output "crop" is the affine from the full image to the 128 (``input_size / 2``) OUTPUT map, the
    frame of the labels and of the network's predictions; the 256 input image's affine is
    ``compose_affine(scale_affine(2), crop)``, i.e. u_in = 2 u_out + 0.5 (pixel centres).
    """

    def __init__(self, input_size: int, method: str, padding: float, augment_color: bool,
                 zoom_in: bool, zoom_scale: tuple[float, float], zoom_shift: float,
                 color_p: float = 0.8, color_on_device: bool = False,
                 color_kind: str = "official", background_photos=None,
                 background_p: float = 0.0):
        _check_options(input_size, method)
        if color_kind not in COLOR_AUGMENTATIONS:
            raise ValueError(f"color_augmentation must be one of {COLOR_AUGMENTATIONS}, got "
                             f"{color_kind!r}")
        if color_kind != "official" and color_on_device:
            raise ValueError(f"color_augmentation={color_kind!r} runs on the host: it needs "
                             "augment_on_device=False")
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
        # The colour augmentation left to the jitted step (zebrajax.training.color): the sample
        # then carries "image_size", the full image's (W, H), beside its "crop".
        self.color_on_device = bool(color_on_device)
        self.color_kind = color_kind  # "official" (p color_p) or "strong" (GDRNPP's, p 0.8)
        if not 0.0 <= background_p <= 1.0:
            raise ValueError(f"background_p must lie in [0, 1], got {background_p}")
        if not isinstance(background_photos, photo_sources.Photos):
            background_photos = photo_sources.Photos(list(background_photos or ()))
        if background_p > 0 and not len(background_photos):
            raise ValueError(f"background_p={background_p} needs background photos "
                             "(train_backgrounds: a folder of photos, 'skimage' or 'ufoai')")
        # photos (paths or arrays) that replace everything outside the object's visible mask
        # with probability background_p, before the colour augmentation (GDRNPP's BG05)
        self.background_photos = background_photos
        self.background_p = float(background_p)

    @classmethod
    def from_config(cls, cfg, **changes) -> "TrainTransform":
        """The training crops of a config (``input_size``, ``crop_method``, ``padding``,
        ``augment_color``, ``zoom_*``), with ``changes`` to those keywords."""
        kw = dict(input_size=cfg.input_size, method=cfg.crop_method, padding=cfg.padding,
                  augment_color=cfg.augment_color, zoom_in=cfg.zoom_in,
                  zoom_scale=tuple(cfg.zoom_scale), zoom_shift=float(cfg.zoom_shift),
                  color_on_device=bool(cfg.get("augment_on_device", False)),
                  color_kind=cfg.get("color_augmentation", "official"),
                  background_p=float(cfg.get("train_background_p", 0.0)))
        if kw["background_p"] > 0:  # listed only where used
            kw["background_photos"] = photo_sources.photo_source(cfg.get("train_backgrounds", ""))
        return cls(**{**kw, **changes})

    @classmethod
    def from_defaults(cls, **changes) -> "TrainTransform":
        return cls.from_config(config.base(), **changes)

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        for key in ("mask_visib", "mask", "code_map"):
            if key not in element:
                raise KeyError(f"training needs {key!r} in the sample (BopSource with_codes=True, "
                               f"with_masks=True); got keys {sorted(element)}")
        element = dict(element)
        img = element["image"]
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        if self.background_p > 0 and rng.random() < self.background_p:
            img = photos_lib.replace_background(img, element["mask_visib"], rng,
                                                self.background_photos)
        if self.augment_color and self.color_kind == "strong":
            img = strong_augment(img, rng, frame=color_frame(element))
        elif self.augment_color and not self.color_on_device:
            img = color_augment(img, rng, self.color_p, frame=color_frame(element))
        element["image"] = img
        if self.zoom_in:
            box = zoom_in_box(element["bbox_visib"], rng, self.zoom_scale, self.zoom_shift,
                              padding=self.padding)
        else:
            box = pad_box(element["bbox_visib"], self.padding)
        sample = crop_sample(element, box, self.input_size, self.method)
        if self.color_on_device:
            sample["image_size"] = np.asarray(_frame(element)[0], np.int32)
        return sample

    def __repr__(self) -> str:
        return (f"TrainTransform(input_size={self.input_size}, method={self.method!r}, "
                f"padding={self.padding}, augment_color={self.augment_color}, "
                f"zoom_in={self.zoom_in}, zoom_scale={self.zoom_scale}, "
                f"zoom_shift={self.zoom_shift}, color_on_device={self.color_on_device}, "
                f"color_kind={self.color_kind!r}, background_p={self.background_p}, "
                f"background_photos={len(self.background_photos)})")


class EvalTransform(grain.transforms.Map):
    """Raw sample -> evaluation sample: :func:`pad_box` around ``element[box_key]``, no
    augmentation, the same outputs as :class:`TrainTransform` (labels only where the sample has
    them)."""

    def __init__(self, input_size: int, method: str, padding: float, box_key: str = "bbox_visib"):
        _check_options(input_size, method)
        self.input_size = int(input_size)
        self.method = method
        self.padding = float(padding)
        self.box_key = box_key

    @classmethod
    def from_config(cls, cfg, **changes) -> "EvalTransform":
        kw = dict(input_size=cfg.input_size, method=cfg.crop_method, padding=cfg.padding)
        return cls(**{**kw, **changes})

    @classmethod
    def from_defaults(cls, **changes) -> "EvalTransform":
        return cls.from_config(config.base(), **changes)

    def map(self, element: dict) -> dict:
        box = pad_box(element[self.box_key], self.padding)
        return crop_sample(element, box, self.input_size, self.method)

    def __repr__(self) -> str:
        return (f"EvalTransform(input_size={self.input_size}, method={self.method!r}, "
                f"padding={self.padding}, box_key={self.box_key!r})")

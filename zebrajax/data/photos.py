"""Photos behind training crops: GDRNPP's background replacement ("BG05": p 0.5), on the host,
before the colour augmentation.  The photos come from :mod:`zebrajax.formats.photos`."""

from __future__ import annotations

import cv2
import numpy as np

from zebrajax.formats.photos import Photos


def photo_crop(rng: np.random.Generator, photo: np.ndarray, h: int, w: int) -> np.ndarray:
    """A random (h, w) window of ``photo`` scaled by 1-2x its cover size, mirrored half of the
    time (as the synthesizer's backgrounds)."""
    ih, iw = photo.shape[:2]
    scale = max(h / ih, w / iw) * rng.uniform(1.0, 2.0)
    sw, sh = max(w, int(np.ceil(iw * scale))), max(h, int(np.ceil(ih * scale)))
    img = cv2.resize(np.ascontiguousarray(photo), (sw, sh), interpolation=cv2.INTER_LINEAR)
    y0, x0 = int(rng.integers(0, sh - h + 1)), int(rng.integers(0, sw - w + 1))
    out = img[y0:y0 + h, x0:x0 + w]
    return np.ascontiguousarray(out[:, ::-1] if rng.random() < 0.5 else out)


def replace_background(img: np.ndarray, keep: np.ndarray, rng: np.random.Generator,
                       photos: Photos) -> np.ndarray:
    """``img`` (H, W, 3) uint8 with every pixel outside ``keep`` (H, W) bool taken from a random
    window of a random photo of ``photos``.  Returns a new array."""
    photo = photos.read(int(rng.integers(len(photos))))
    h, w = img.shape[:2]
    bg = photo_crop(rng, photo, h, w)
    return np.where(np.asarray(keep, bool)[..., None], img, bg)

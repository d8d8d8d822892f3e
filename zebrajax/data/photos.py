"""Photos behind training crops: GDRNPP's background replacement ("BG05": p 0.5), on the host,
before the colour augmentation.  The photos come from :mod:`zebrajax.formats.photos`."""

from __future__ import annotations

import numpy as np

from zebrajax.formats.photos import Photos, photo_crop


def replace_background(img: np.ndarray, keep: np.ndarray, rng: np.random.Generator,
                       photos: Photos) -> np.ndarray:
    """``img`` (H, W, 3) uint8 with every pixel outside ``keep`` (H, W) bool taken from a random
    window of a random photo of ``photos``.  Returns a new array."""
    photo = photos.read(int(rng.integers(len(photos))))
    h, w = img.shape[:2]
    bg = photo_crop(rng, photo, h, w)
    return np.where(np.asarray(keep, bool)[..., None], img, bg)

"""Generic photos (none showing a dataset object) behind training crops: GDRNPP's background
replacement ("BG05": p 0.5), on the host, before the colour augmentation.

A folder's images are listed once (:func:`list_photos`) and read when drawn, so a loader worker
holds paths, not pixels.  ``"skimage"`` names scikit-image's six sample photos (held in memory).
"""

from __future__ import annotations

import os

import cv2
import numpy as np

PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
SKIMAGE = "skimage"


def list_photos(folder: str) -> list[str]:
    """The image files under ``folder`` (recursively, sorted): a FileNotFoundError for a missing
    folder and a ValueError for one without images, both naming it."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"photos folder not found: {folder}")
    out = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        out.extend(os.path.join(root, n) for n in sorted(files)
                   if n.lower().endswith(PHOTO_EXTENSIONS))
    if not out:
        raise ValueError(f"photos folder has no readable images ({', '.join(PHOTO_EXTENSIONS)}): "
                         f"{folder}")
    return out


def photo_source(spec: str) -> list:
    """``""``: none; ``"skimage"``: scikit-image's sample photos (arrays); else a folder's files."""
    if not spec:
        return []
    if spec == SKIMAGE:
        from zebrajax.rendering.photo import natural_images

        return natural_images(SKIMAGE)
    return list_photos(spec)


def read_photo(item) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a photo path (or an array, returned as it is)."""
    if not isinstance(item, str):
        return item
    img = cv2.imread(item, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{item}: OpenCV cannot decode this photo")
    return img[:, :, ::-1]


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
                       photos: list) -> np.ndarray:
    """``img`` (H, W, 3) uint8 with every pixel outside ``keep`` (H, W) bool taken from a random
    window of a random photo of ``photos`` (paths or arrays).  Returns a new array."""
    photo = read_photo(photos[int(rng.integers(len(photos)))])
    h, w = img.shape[:2]
    bg = photo_crop(rng, photo, h, w)
    return np.where(np.asarray(keep, bool)[..., None], img, bg)

"""Folders and archives of generic photos (none showing a dataset object): the textures and
backgrounds of synthetic scenes (``synthetic.backgrounds``) and the photos behind training crops
(``train_backgrounds``, :mod:`zebrajax.data.photos`).

Sources (:func:`photo_source`): a folder (its images listed once, read when drawn, so a loader
worker holds paths, not pixels); ``"skimage"``, scikit-image's six sample photos (held in
memory); ``"ufoai"``, the photographic textures of Debian's ``ufoai-textures`` package
(``apt-get install ufoai-textures``: 336 MB, GPL-2+ / GPL-2 / public domain / Expat / CC-BY(-SA)
3.0): brick, stone, plaster, wood, doors, carpets, bark, rock, grass, street and shop photos of
13 folders of its ``0textures.pk3`` (a zip), the normal, gloss and glow maps left out, those of
at least 128 px that are not flat (1,075 of ufoai-textures 2.5-2); read from the zip, nothing
extracted.
"""

from __future__ import annotations

import os
import re
import zipfile

import cv2
import numpy as np

PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
SKIMAGE = "skimage"
UFOAI = "ufoai"
UFOAI_PK3 = "/usr/share/games/ufoai/base/0textures.pk3"  # where apt installs ufoai-textures
UFOAI_FOLDERS = ("tex_mattn", "tex_buildings", "tex_ctp1", "tex_nature", "tex_pics",
                 "tex_material", "tex_streets", "tex_furniture", "tex_doors", "tex_shop",
                 "tex_terrain", "tex_buildings_snow", "tex_dirt")  # the photographic ones
_MAPS = re.compile(r"_(nm|sm|gloss|glow|bump|norm|spec|g|h|s|n)$", re.IGNORECASE)
MIN_SIDE = 128  # px: smaller archive images are left out
MIN_STD = 4.0  # grey levels: flatter archive images (blank, alpha-only) are left out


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


class Photos:
    """Photos read when drawn: arrays, image files, or members of one zip archive (its handle
    opened on first use in each process and never pickled)."""

    def __init__(self, items: list, archive: str = ""):
        self.items, self.archive = list(items), archive
        self._zip = None

    def __len__(self) -> int:
        return len(self.items)

    def __getstate__(self):
        return {"items": self.items, "archive": self.archive, "_zip": None}

    def read(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of photo ``i``."""
        item = self.items[i]
        if not isinstance(item, str):
            return item
        if self.archive:
            if self._zip is None:
                self._zip = zipfile.ZipFile(self.archive)
            img = cv2.imdecode(np.frombuffer(self._zip.read(item), np.uint8), cv2.IMREAD_COLOR)
            where = f"{self.archive}:{item}"
        else:
            img, where = cv2.imread(item, cv2.IMREAD_COLOR), item
        if img is None:
            raise ValueError(f"{where}: OpenCV cannot decode this photo")
        return img[:, :, ::-1]


def ufoai_photos(pk3: str = UFOAI_PK3) -> Photos:
    """The photographic textures of ``ufoai-textures`` (module docstring), each decoded once to
    leave out the small and the flat ones (about 3 s)."""
    if not os.path.isfile(pk3):
        raise FileNotFoundError(f"{pk3} not found: the 'ufoai' photos are Debian's "
                                "ufoai-textures package (apt-get install ufoai-textures)")
    keep = []
    with zipfile.ZipFile(pk3) as z:
        for name in sorted(z.namelist()):
            parts = name.split("/")
            if len(parts) != 3 or parts[1] not in UFOAI_FOLDERS:
                continue
            stem, _, ext = parts[2].rpartition(".")
            if ext.lower() not in ("jpg", "png") or _MAPS.search(stem):
                continue
            img = cv2.imdecode(np.frombuffer(z.read(name), np.uint8), cv2.IMREAD_GRAYSCALE)
            if img is not None and min(img.shape) >= MIN_SIDE and img.std() >= MIN_STD:
                keep.append(name)
    return Photos(keep, archive=pk3)


SKIMAGE_NAMES = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry",
                 "hubble_deep_field")


def skimage_photos() -> list[np.ndarray]:
    """scikit-image's six sample photos (none shows a BOP object), (H, W, 3) uint8 RGB; an
    ImportError that says how to install it where it is absent."""
    try:
        from skimage import data as skdata
    except ImportError:
        raise ImportError("backgrounds 'skimage' needs scikit-image (pip install "
                          "scikit-image), or give a folder of images") from None
    return [np.asarray(getattr(skdata, name)())[:, :, :3].astype(np.uint8)
            for name in SKIMAGE_NAMES]


def photo_source(spec: str) -> Photos:
    """``""``: none; ``"skimage"``: scikit-image's sample photos; ``"ufoai"``: Debian's
    ufoai-textures (:func:`ufoai_photos`); else the images under the folder ``spec``."""
    if not spec:
        return Photos([])
    if spec == SKIMAGE:
        return Photos(skimage_photos())
    if spec == UFOAI:
        return ufoai_photos()
    return Photos(list_photos(spec))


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

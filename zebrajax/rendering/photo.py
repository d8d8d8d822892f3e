"""Image-space parts of synthesis: backgrounds, textures, light colours and camera effects.

Every function takes the ``np.random.Generator`` it draws from (no global RNG), so a synthetic
image stays a pure function of (seed, index).
"""

from __future__ import annotations

import cv2
import numpy as np

from zebrajax.formats import photos
from zebrajax.rendering.renderer import DISPLAY_GAMMA


def _value_noise(rng, h, w, octaves=4) -> np.ndarray:
    out = np.zeros((h, w, 3), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells, cells, 3)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    return np.clip(out / total, 0, 1)


def procedural_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(H, W, 3) uint8: one of gradient, value noise, clutter of shapes, stripes/checker."""
    kind = rng.integers(4)
    base = rng.random(3)
    if kind == 0:  # linear gradient between two colours
        a, b = rng.random(3), rng.random(3)
        ang = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        s = (np.cos(ang) * xx / w + np.sin(ang) * yy / h)
        s = (s - s.min()) / max(np.ptp(s), 1e-6)
        img = a[None, None] * (1 - s[..., None]) + b[None, None] * s[..., None]
    elif kind == 1:  # coloured value noise
        img = 0.5 * base[None, None] + 0.5 * _value_noise(rng, h, w)
    elif kind == 2:  # clutter of random rectangles and circles
        img = np.tile(base[None, None], (h, w, 1)).astype(np.float32)
        for _ in range(int(rng.integers(15, 60))):
            col = tuple(float(c) for c in rng.random(3))
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            r = int(rng.integers(5, max(6, min(h, w) // 4)))
            if rng.random() < 0.5:
                cv2.circle(img, (x, y), r, col, -1)
            else:
                cv2.rectangle(img, (x - r, y - r // 2), (x + r, y + r // 2), col, -1)
    else:  # stripes or a checkerboard
        yy, xx = np.mgrid[0:h, 0:w]
        period = int(rng.integers(8, 80))
        if rng.random() < 0.5:
            pattern = ((xx // period + yy // period) % 2).astype(np.float32)
        else:
            pattern = ((xx * np.cos(rng.uniform(0, np.pi)) + yy * np.sin(rng.uniform(0, np.pi)))
                       // period % 2).astype(np.float32)
        a, b = rng.random(3), rng.random(3)
        img = a[None, None] * (1 - pattern[..., None]) + b[None, None] * pattern[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


SKIMAGE_BACKGROUNDS = photos.SKIMAGE  # background_dir value: scikit-image's sample photos


def natural_images(background_dir: str) -> list[np.ndarray]:
    """Natural background images: none for "" (procedural backgrounds only), scikit-image's
    sample photos for ``"skimage"`` (an error where it is not installed), the photographic
    textures of Debian's ufoai-textures for ``"ufoai"``, else every image under the folder
    ``background_dir`` (:func:`zebrajax.formats.photos.photo_source`); those larger than
    :data:`NATURAL_MAX_SIDE` px are scaled down.  Never a silent choice: the same config gives the
    same data on every machine."""
    if not background_dir:
        return []
    source = photos.photo_source(background_dir)
    if background_dir == SKIMAGE_BACKGROUNDS:
        return list(source.items)  # small: kept as they are
    out = []
    for img in _readable(source, background_dir):
        scale = NATURAL_MAX_SIDE / max(img.shape[:2])
        if scale < 1:  # textures are 128-256 px and backgrounds 640 x 480: bound the memory
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        out.append(np.ascontiguousarray(img))
    return out


def natural_count(background_dir: str) -> int:
    """``len(natural_images(background_dir))`` (what ``synthesis.json`` records), without keeping
    or scaling the pixels: scikit-image's photos are arrays and the ufoai listing decodes each of
    its photos to choose it, so only a folder's images are read here."""
    if not background_dir:
        return 0
    source = photos.photo_source(background_dir)
    if background_dir in (SKIMAGE_BACKGROUNDS, photos.UFOAI):
        return len(source)
    return sum(1 for _ in _readable(source, background_dir))


def _readable(source: photos.Photos, background_dir: str):
    """The photos of ``source`` that decode (an unreadable file in a folder is skipped); a
    ValueError naming the folder where none does."""
    n = 0
    for i in range(len(source)):
        try:
            img = source.read(i)
        except ValueError:
            continue
        n += 1
        yield img
    if not n:
        raise ValueError(f"--backgrounds folder has no readable images: {background_dir}")


NATURAL_MAX_SIDE = 800  # px: natural images are kept at most this large


def random_background(rng, h, w, natural: list[np.ndarray]) -> np.ndarray:
    """A procedural background, or (half the time when available) a random crop of a natural one."""
    if natural and rng.random() < 0.5:
        return photos.photo_crop(rng, natural[int(rng.integers(len(natural)))], h, w)
    return procedural_background(rng, h, w)


def photometric_noise(rng, img: np.ndarray) -> np.ndarray:
    """Brightness/contrast jitter, optional slight blur, Gaussian sensor noise."""
    x = img.astype(np.float32)
    x = (x - 128.0) * rng.uniform(0.8, 1.2) + 128.0 + rng.uniform(-20, 20)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.0))
    x += rng.normal(0.0, rng.uniform(0.0, 6.0), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)




def kelvin_rgb(temperature: float) -> np.ndarray:
    """(3,) the RGB colour of a black body at ``temperature`` K (1000-40000), max channel 1:
    Tanner Helland's fit to Mitchell Charity's blackbody table (6600 K is white)."""
    t = float(np.clip(temperature, 1000.0, 40000.0)) / 100.0
    if t <= 66:
        r = 255.0
        g = 99.4708025861 * np.log(t) - 161.1195681661
        b = 0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0
    rgb = np.clip(np.array([r, g, b]), 0.0, 255.0) / 255.0
    return rgb / rgb.max()


def kelvin_linear(temperature: float) -> np.ndarray:
    """(3,) :func:`kelvin_rgb` as a light's linear RGB colour (max channel 1).  The fit gives the
    colour as displayed (sRGB-like); the renderer lights in linear RGB and gamma-encodes its
    output (:data:`~zebrajax.rendering.renderer.DISPLAY_GAMMA`), so a white surface under this light
    alone is seen in :func:`kelvin_rgb`'s colour, not in a paler one."""
    return kelvin_rgb(temperature) ** DISPLAY_GAMMA


def surface_texture(rng: np.random.Generator, size: int, natural: list[np.ndarray]) -> np.ndarray:
    """(size, size, 3) uint8 texture of a table top or a distractor: a procedural pattern
    (:func:`procedural_background`), wood-like grain, or (when given) a crop of a natural image."""
    if natural and rng.random() < 0.3:
        return random_background(rng, size, size, natural)
    if rng.random() < 0.25:  # wood-like grain: stretched noise between two browns/greys
        a, b = rng.random(3) * 0.6 + 0.2, rng.random(3) * 0.6 + 0.2
        noise = _value_noise(rng, size, size // 8 + 1, octaves=3)[..., 0]
        noise = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
        s = 0.5 + 0.5 * np.sin(noise * rng.uniform(10, 40))
        img = a[None, None] * (1 - s[..., None]) + b[None, None] * s[..., None]
        if rng.random() < 0.5:
            img = np.transpose(img, (1, 0, 2))
        return (np.clip(img, 0, 1) * 255).astype(np.uint8)
    return procedural_background(rng, size, size)


MOTION_BLUR_SIZES = (3, 5, 7)  # odd: an even kernel has no centre pixel and shifts the image


def motion_blur(x: np.ndarray, k: int, angle_deg: float) -> np.ndarray:
    """A linear motion blur of ``k`` px (odd) at ``angle_deg``: a line kernel rotated about its
    centre pixel, which ``filter2D`` anchors at the output pixel, so the image does not move (an
    even kernel's centroid lies half a pixel off its anchor: up to 0.86 px of shift)."""
    if k < 1 or k % 2 == 0:
        raise ValueError(f"motion blur kernel size must be odd and positive, got {k}")
    kernel = np.zeros((k, k), np.float32)
    kernel[k // 2, :] = 1.0 / k
    rot = cv2.getRotationMatrix2D((k // 2, k // 2), angle_deg, 1.0)
    kernel = cv2.warpAffine(kernel, rot, (k, k))
    return cv2.filter2D(x, -1, kernel / max(float(kernel.sum()), 1e-6))


def camera_effects(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """A camera's imperfections on a rendered (H, W, 3) uint8 RGB image, each drawn at random:
    white balance (per-channel gains 0.85-1.15), exposure (2^U[-0.8, 0.4]), contrast / gamma,
    defocus (p 0.4, Gaussian sigma 0.3-1.4 px) or motion blur (p 0.15, 3, 5 or 7 px), shot and read
    noise, and a JPEG round trip at quality 45-95."""
    x = img.astype(np.float32) / 255.0
    x = x * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    x = x * np.float32(2.0 ** rng.uniform(-0.8, 0.4))
    x = np.clip(x, 0.0, 1.0) ** np.float32(rng.uniform(0.8, 1.25))
    x = (x - 0.5) * np.float32(rng.uniform(0.8, 1.15)) + 0.5
    u = rng.random()
    if u < 0.4:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.4))
    elif u < 0.55:
        x = motion_blur(x, int(rng.choice(MOTION_BLUR_SIZES)), rng.uniform(0, 180))
    shot, read = rng.uniform(0.0, 0.02), rng.uniform(0.002, 0.02)
    sigma = np.sqrt(shot * np.clip(x, 0, 1) / 10.0 + read ** 2)
    x = x + sigma * rng.standard_normal(x.shape).astype(np.float32)
    out = np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY,
                                                     int(rng.integers(45, 96))])
    if not ok:
        raise RuntimeError("OpenCV could not JPEG-encode a synthetic image")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()

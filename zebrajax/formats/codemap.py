"""Code-map and mask files: lossless 24-bit code maps in 8-bit RGB PNGs, BOP masks.

A code map is an (H, W) int32 image of face codes with ``BACKGROUND = -1``; on disk it is an
8-bit 3-channel PNG holding ``value = code + 1`` (0 = background) as R = value >> 16,
G = (value >> 8) & 255, B = value & 255 (codes up to 2**24 - 2).  Writes are atomic.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from zebrajax import storage

BACKGROUND = -1


def codes_to_rgb(codes: np.ndarray) -> np.ndarray:
    """(...,) codes < 2**24 -> (..., 3) uint8 colours, R = bits 16-23, G = 8-15, B = 0-7."""
    c = np.asarray(codes, np.uint32)
    return np.stack([(c >> 16) & 255, (c >> 8) & 255, c & 255], axis=-1).astype(np.uint8)


def rgb_to_codes(rgb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`codes_to_rgb`: (..., 3) uint8 -> (...,) int32."""
    rgb = np.asarray(rgb).astype(np.int32)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]



def write_code_map(path: str, codes: np.ndarray) -> None:
    """Write an (H, W) int code map (BACKGROUND = -1) losslessly and atomically.

    Format: an 8-bit 3-channel PNG holding ``value = code + 1`` (0 = background) as
    R = value >> 16, G = (value >> 8) & 255, B = value & 255 in RGB order (codes up to 2**24 - 2).
    """
    codes = np.asarray(codes)
    if codes.max(initial=-1) >= 2**24 - 1:
        raise ValueError(f"{path}: codes must be < 2**24 - 1 to be stored")
    value = (codes.astype(np.int64) + 1).astype(np.uint32)
    rgb = codes_to_rgb(value)
    storage.write_image(path, np.ascontiguousarray(rgb[:, :, ::-1]))


def read_code_map(path: str) -> np.ndarray:
    """Read a code map written by :func:`write_code_map`: (H, W) int32, BACKGROUND = -1."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"expected code map not found: {path}")
    bgr = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"{path}: not a zebrajax code map (8-bit 3-channel PNG)")
    return rgb_to_codes(bgr[:, :, ::-1]) - 1


def write_mask(path: str, mask: np.ndarray) -> None:
    """Write a BOP mask (0/255 8-bit PNG) atomically."""
    storage.write_image(path, np.where(mask, 255, 0).astype(np.uint8))

"""Evaluation pictures (OpenCV only): pose overlays, bit planes, the per-bit error histogram."""

from __future__ import annotations


import cv2
import numpy as np

from zebrajax import storage
from zebrajax.evaluation import metrics


def overlay(image, K, est, gt, pts) -> np.ndarray:
    """GT points in green, estimate in magenta (an (H, W) gray image becomes RGB)."""
    out = np.repeat(image[:, :, None], 3, axis=2) if image.ndim == 2 else image.copy()
    sub = pts[:: max(1, len(pts) // 3000)]
    for (R, t), col in ((gt, (0, 255, 0)), (est, (255, 0, 255))):
        if R is None:
            continue
        uv = np.round(metrics.project(K, metrics.transform_points(R, t, sub))).astype(int)
        ok = ((uv[:, 0] >= 0) & (uv[:, 0] < out.shape[1])
              & (uv[:, 1] >= 0) & (uv[:, 1] < out.shape[0]))
        out[uv[ok, 1], uv[ok, 0]] = col
    return out


def bit_planes_picture(pred_codes: np.ndarray, gt_codes: np.ndarray, bits: int) -> np.ndarray:
    """Rows: predicted and ground-truth bit planes (MSB left), white = 1, grey = background."""
    rows = []
    for codes in (pred_codes, gt_codes):
        tiles = []
        for j in range(bits):
            plane = ((np.maximum(codes, 0) >> (bits - 1 - j)) & 1).astype(np.uint8) * 255
            plane = np.where(codes < 0, 60, plane).astype(np.uint8)
            tiles.append(np.pad(plane, 2, constant_values=0))
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def histogram_picture(rates: np.ndarray, title: str = "per-bit error rate") -> np.ndarray:
    """A bar chart (RGB uint8) of per-bit error rates, bit 1 (MSB) on the left."""
    n = len(rates)
    W, H, m = 40 * n + 80, 320, 40
    img = np.full((H, W, 3), 255, np.uint8)
    top = max(0.5, float(np.nanmax(rates)) if n else 0.5)
    for j, r in enumerate(rates):
        x0 = m + 40 * j + 6
        h = int((H - 2 * m) * (0 if not np.isfinite(r) else r) / top)
        cv2.rectangle(img, (x0, H - m - h), (x0 + 26, H - m), (60, 90, 200), -1)
        cv2.putText(img, str(j + 1), (x0 + 4, H - m + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1)
    cv2.line(img, (m, H - m), (W - m // 2, H - m), (0, 0, 0), 1)
    cv2.putText(img, f"{title} (max {top:.2f})", (m, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1)
    return img


def write_png(path: str, rgb: np.ndarray) -> None:
    """An RGB (or grey) picture written whole (``storage.write_image``: a failure raises)."""
    img = rgb[:, :, ::-1] if rgb.ndim == 3 else rgb
    storage.write_image(path, np.ascontiguousarray(img))

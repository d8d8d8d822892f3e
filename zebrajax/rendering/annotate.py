"""Scene annotation as the BOP toolkit computes it: full and visible masks, ``scene_gt_info``."""

from __future__ import annotations

import numpy as np

from zebrajax.rendering.renderer import Renderer, pose_matrix


def visible_masks(depths: list[np.ndarray]) -> list[np.ndarray]:
    """Visible masks from the individual depth renders of the objects of one image.

    A pixel belongs to the object with the smallest positive depth (ties: the lower index), so the
    visible masks are disjoint and their union is the union of the full masks.

    Args:
      depths: per object (H, W) depth, 0 = not covered.
    Returns:
      per object (H, W) bool visible mask.
    """
    if not depths:
        return []
    stack = np.stack([np.where(d > 0, d, np.inf) for d in depths])  # (n, H, W)
    front = np.argmin(stack, axis=0)
    covered = np.isfinite(stack).any(axis=0)
    return [(front == i) & covered for i in range(len(depths))]


def bbox_from_mask(mask: np.ndarray, offset=(0, 0)) -> list[int]:
    """BOP box [x, y, w, h] of a mask with w = x_max - x_min (toolkit ``calc_2d_bbox``).

    ``offset`` (ox, oy) is subtracted, for masks rendered on an enlarged canvas.  An empty mask
    gives [-1, -1, -1, -1], as in BOP's ``scene_gt_info``.
    """
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()) - offset[0], int(ys.min()) - offset[1]
    return [x0, y0, int(xs.max()) - int(xs.min()), int(ys.max()) - int(ys.min())]


def _leaves_image(vertices: np.ndarray, T: np.ndarray, K: np.ndarray, width: int,
                  height: int) -> bool:
    """Whether any posed vertex projects outside the image (or lies behind the camera)."""
    p = vertices @ T[:3, :3].T + T[:3, 3]
    if np.any(p[:, 2] <= 0):
        return True
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return bool(u.min() < -0.5 or v.min() < -0.5 or u.max() > width - 0.5 or v.max() > height - 0.5)


class SceneAnnotator:
    """Full masks, visible masks and ``scene_gt_info`` entries for the objects of an image.

    It computes them as the BOP toolkit's ``calc_gt_info.py`` does: ``px_count_all`` and
    ``bbox_obj`` over the whole silhouette, also the part outside the image (rendered on a canvas
    three times the image size), ``px_count_visib`` and ``bbox_visib`` over the visible mask inside
    the image, ``visib_fract = px_count_visib / px_count_all``, and boxes [-1, -1, -1, -1] when
    nothing is visible.  Occlusion comes from the other objects of the scene only (there is no
    sensor depth), so ``px_count_valid`` is the in-image full-silhouette count.
    """

    def __init__(self, width: int, height: int, backend: str | None = None,
                 pixel_center: str = "bop"):
        self.width, self.height = width, height
        self._backend, self._pixel_center = backend, pixel_center
        self.renderer = Renderer(width, height, backend, pixel_center)
        self._large: Renderer | None = None
        self._meshes: dict[object, tuple[np.ndarray, np.ndarray]] = {}

    def add(self, key, vertices: np.ndarray, faces: np.ndarray) -> None:
        vertices = np.asarray(vertices, np.float64)
        self._meshes[key] = (vertices, np.asarray(faces))
        self.renderer.add_mask_model(key, vertices, faces)
        if self._large is not None:
            self._large.add_mask_model(key, vertices, faces)

    def has(self, key) -> bool:
        return key in self._meshes

    def _large_renderer(self) -> Renderer:
        if self._large is None:
            self._large = Renderer(3 * self.width, 3 * self.height, self._backend,
                                   self._pixel_center)
            for key, (v, f) in self._meshes.items():
                self._large.add_mask_model(key, v, f)
        return self._large

    def annotate(self, keys: list, Rs: list, ts: list, K: np.ndarray,
                 scene_depth: np.ndarray | None = None, tolerance: float = 2.0) -> list[dict]:
        """Per instance: {"mask", "mask_visib", "depth", "gt_info"} (gt_info as in BOP's JSON).

        ``scene_depth`` (H, W) mm, the depth of everything in the image (also surfaces that are
        not annotated objects: a table, distractors), hides an object's pixel wherever it lies
        more than ``tolerance`` mm behind it, as the BOP toolkit's visibility test with a
        depth image does."""
        K = np.asarray(K, np.float64)
        poses = [pose_matrix(R, t) for R, t in zip(Rs, ts)]
        depths = [self.renderer.render_depth(k, T[:3, :3], T[:3, 3], K)
                  for k, T in zip(keys, poses)]
        visib = visible_masks(depths)
        if scene_depth is not None:
            front = np.where(scene_depth > 0, scene_depth, np.inf) + tolerance
            visib = [mv & (d <= front) for mv, d in zip(visib, depths)]
        out = []
        for key, T, depth, mv in zip(keys, poses, depths, visib):
            mask = depth > 0
            px_all = int(mask.sum())
            offset = (0, 0)
            large_mask = mask
            if _leaves_image(self._meshes[key][0], T, K, self.width, self.height):
                K_large = K.copy()
                K_large[0, 2] += self.width
                K_large[1, 2] += self.height
                large_mask = self._large_renderer().render_depth(
                    key, T[:3, :3], T[:3, 3], K_large) > 0
                px_all = int(large_mask.sum())
                offset = (self.width, self.height)
            px_visib = int(mv.sum())
            info = {
                "bbox_obj": (bbox_from_mask(large_mask, offset) if px_visib > 0
                             else [-1, -1, -1, -1]),
                "bbox_visib": bbox_from_mask(mv),
                "px_count_all": px_all,
                "px_count_valid": int(mask.sum()),
                "px_count_visib": px_visib,
                "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
            }
            out.append({"mask": mask, "mask_visib": mv, "depth": depth, "gt_info": info})
        return out

    def close(self) -> None:
        self.renderer.close()
        if self._large is not None:
            self._large.close()

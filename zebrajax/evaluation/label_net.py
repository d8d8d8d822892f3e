"""A stand-in for the network made from ground-truth code maps (``evaluate --codes-from-labels``):
the check of data, geometry and solver to run before training."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from zebrajax.data import crops as crops_lib
from zebrajax.surface import codes as codes_lib


def label_apply_fn(code_map: np.ndarray, bits: int):
    """An ``apply_fn`` for :class:`zebrajax.pose.predictor.Predictor` that crops a full-image
    code map (-1 = background) with the affines: +-10 logits for the mask and for every bit."""
    def apply_fn(images, crops):
        s = images.shape[1] // 2
        masks, logits = [], []
        for A in np.asarray(crops):
            c = crops_lib.warp_labels(code_map, A, s, fill=-1)
            masks.append(np.where(c >= 0, 10.0, -10.0))
            b = codes_lib.codes_to_bits(np.maximum(c, 0).astype(np.uint32), bits).astype(np.float32)
            logits.append((2.0 * b - 1.0) * 10.0)
        return jnp.asarray(np.stack(masks), jnp.float32), jnp.asarray(np.stack(logits), jnp.float32)

    return apply_fn

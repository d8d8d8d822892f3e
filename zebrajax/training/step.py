"""One optimisation step, pure: network, loss with the carried EMA histogram, Adam."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from zebrajax.model import losses
from zebrajax.model.network import normalize_images, object_index
from zebrajax.training import color
from zebrajax.training.state import TrainState


def train_step(state: TrainState, batch: dict, *, net, loss_cfg: losses.LossConfig, tx,
               bgr: bool, seed: int = 0, objects: tuple = (), device_color: bool = False):
    """One step (jit it with the static keywords bound).  Returns (new state, metrics, finite
    flag: whether the loss and every gradient were finite).

    ``objects``: the obj ids of a multi-object network's heads, in order (``cfg.objects``);
    each sample's ``batch["obj_id"]`` picks its head and its histogram row.  Empty for a
    one-object network.

    The "dropout" random stream (stochastic depth of the EfficientNet encoders) is a function
    of ``seed`` and the step alone, so a resumed run draws what an uninterrupted one draws.

    ``device_color``: the official colour augmentation runs here on the crops
    (:mod:`zebrajax.training.color`, keyed by ``seed`` and the step), for batches whose host
    transform left it out (``augment_on_device``; the batch carries ``image_size``)."""
    images = batch["image"]
    if device_color:
        images = color.augment_batch(color.step_key(seed, state.step), images, batch["crop"],
                                     batch["image_size"])
    x = normalize_images(images, bgr)
    rng = jax.random.fold_in(jax.random.key(seed), state.step)
    index = object_index(batch["obj_id"], objects) if objects else None

    def loss_fn(params):
        out, updates = net.apply({"params": params, "batch_stats": state.batch_stats}, x,
                                 train=True, mutable=["batch_stats"], rngs={"dropout": rng},
                                 obj_index=index)
        loss, aux = losses.zebrapose_loss(out, batch, state.hist, state.step, loss_cfg, index)
        return loss, (aux, updates["batch_stats"])

    (loss, (aux, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, u: p + u, state.params, updates)
    new = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                        opt_state=opt_state, hist=aux["hist"])
    finite = jnp.isfinite(loss) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
    return new, aux["metrics"], finite

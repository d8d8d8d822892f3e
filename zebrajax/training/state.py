"""The carried training state: everything a resumed run needs, in one pytree."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from zebrajax.model import backbone, losses, network


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32, number of steps taken
    params: Any
    batch_stats: Any  # BatchNorm running statistics
    opt_state: Any
    hist: jax.Array  # (n_digits,) float32 EMA bit-error histogram; (K, n_digits) for K objects

    @property
    def variables(self) -> dict:
        """{"params", "batch_stats"}: the network, all that inference needs."""
        return {"params": self.params, "batch_stats": self.batch_stats}

    @property
    def train_items(self) -> dict:
        """The optimizer-side rest of the state (checkpointed apart from the variables)."""
        return {"step": self.step, "opt_state": self.opt_state, "hist": self.hist}

    @classmethod
    def from_items(cls, variables: dict, train: dict) -> "TrainState":
        return cls(params=variables["params"], batch_stats=variables["batch_stats"], **train)


def learning_rate(cfg):
    """The learning rate: a float for ``optim.schedule = "constant"`` (the paper: 2e-4 fixed),
    else an optax schedule of the step: linear warm-up over ``optim.warmup_steps`` then cosine
    decay to ``optim.final_lr_fraction`` x the peak at ``num_steps``."""
    o = cfg.optim
    schedule = o.schedule
    if schedule == "constant":
        return o.learning_rate
    if schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0 if o.warmup_steps else o.learning_rate, peak_value=o.learning_rate,
            warmup_steps=o.warmup_steps, decay_steps=max(cfg.num_steps, o.warmup_steps + 1),
            end_value=o.learning_rate * o.final_lr_fraction)
    raise ValueError(f"optim.schedule must be 'constant' or 'cosine', got {schedule!r}")


def param_groups(cfg, params) -> Any:
    """``params``' tree with each leaf labelled "backbone" (a layer that ``backbone_weights``
    loads: :func:`zebrajax.model.backbone.is_pretrained`) or "rest"."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "backbone" if backbone.is_pretrained(str(path[0].key), cfg.net.encoder,
                                                           cfg.net.tail)
        else "rest", params)


def make_optimizer(cfg) -> optax.GradientTransformation:
    """Adam (the paper: fixed 2e-4, no weight decay) with :func:`learning_rate`.

    With ``backbone_weights`` set and ``optim.backbone_lr_scale`` != 1, the loaded ImageNet
    layers get their own Adam at ``backbone_lr_scale`` x the learning rate (0 = frozen: their
    weights never change; their BatchNorm statistics still follow the batches) and the rest
    the full rate (:func:`param_groups`).
    """
    o = cfg.optim
    scale = float(o.backbone_lr_scale)
    if scale < 0:
        raise ValueError(f"optim.backbone_lr_scale must be >= 0, got {scale}")

    def adam(lr):
        return optax.adam(lr, b1=o.b1, b2=o.b2, eps=o.eps)

    lr = learning_rate(cfg)
    if not cfg.backbone_weights or scale == 1.0:
        return adam(lr)
    if scale == 0.0:
        backbone_tx = optax.set_to_zero()
    else:
        backbone_tx = adam((lambda step: scale * lr(step)) if callable(lr) else scale * lr)
    return optax.multi_transform({"backbone": backbone_tx, "rest": adam(lr)},
                                 lambda params: param_groups(cfg, params))


def abstract(cfg, tx: optax.GradientTransformation, sharding=None) -> TrainState:
    """Shapes and dtypes of the state (placed with ``sharding``), to restore a checkpoint into
    without initialising (and compiling) the network first."""
    shapes = jax.eval_shape(lambda k: create(cfg, k, tx, load_backbone=False), jax.random.key(0))
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), shapes)


def create(cfg, rng: jax.Array, tx: optax.GradientTransformation,
           load_backbone: bool = True) -> TrainState:
    """A fresh state (call under jit to create it directly with the wanted shardings).

    With ``cfg.backbone_weights`` set (and ``load_backbone``), the stem, layer1 and layer2 are
    replaced by those torchvision ResNet-34 weights (:func:`zebrajax.model.backbone.load_backbone`);
    the file is read while tracing.  :func:`abstract` passes ``load_backbone=False``: shapes do
    not depend on it, and restoring a checkpoint must not need the weight file.
    """
    rng_init, _ = jax.random.split(rng)  # (the second half seeded a field nothing read)
    variables = network.init_variables(network.make_net(cfg), rng_init, cfg.input_size)
    if load_backbone and cfg.backbone_weights:
        variables = backbone.load_backbone(variables, cfg.backbone_weights, cfg.net)
    params = variables["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                      batch_stats=variables["batch_stats"], opt_state=tx.init(params),
                      hist=losses.init_hist(losses.LossConfig.from_config(cfg),
                                            network.num_heads(cfg)))

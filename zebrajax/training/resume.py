"""Resuming a workdir with a changed config: which fields changed, and whether that is allowed.

A resumed run continues the saved one only if nothing that changes the result changed.  The
fields that do not (logging, checkpoint cadence, loader processes, inference and evaluation
settings, ``num_steps`` under a constant learning rate) may change freely; any other difference
is an error listing the fields, unless ``--allow-config-change`` names them (then it is logged).
"""

from __future__ import annotations

import json

from zebrajax import config as config_lib

# Fields that do not change what is trained (exact names, or a section with a trailing dot).
FREE = ("name", "num_workers", "log_every", "checkpoint_every", "keep_checkpoints", "val_split",
        "val_every", "val_max_images", "loader_cache_mb", "prepare_labels", "distributed",
        "test_split", "test_min_visib_fract", "net.conv_impl", "synthetic.workers",
        "synthetic.test_images", "synthetic.val_images", "pnp.")


def _leaves(node, prefix=""):
    for k, v in node.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield prefix + k, v


def _free(key: str, cfg) -> bool:
    if key == "num_steps":  # a constant learning rate does not depend on the step count
        return cfg.optim.schedule == "constant"
    return any(key == f or (f.endswith(".") and key.startswith(f)) for f in FREE)


def changed_fields(saved: dict, cfg) -> dict[str, tuple]:
    """{field: (saved value, new value)} of the result-changing fields that differ."""
    old = json.loads(config_lib.restore(saved).to_json())
    new = json.loads(cfg.to_json())
    old_leaves = dict(_leaves(old))
    return {k: (old_leaves.get(k), v) for k, v in _leaves(new)
            if old_leaves.get(k) != v and not _free(k, cfg)}


def check(saved: dict, cfg, allowed=(), where: str = "") -> dict[str, tuple]:
    """Raise a ValueError listing the changed fields not in ``allowed``; return the allowed
    changes (to be logged)."""
    changed = changed_fields(saved, cfg)
    refused = {k: v for k, v in changed.items() if k not in set(allowed)}
    if refused:
        lines = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in sorted(refused.items()))
        raise ValueError(
            f"{where}: the config differs from the one this run was trained with ({lines}). "
            "Use a new --workdir, undo the change, or resume anyway with "
            f"--allow-config-change {','.join(sorted(refused))}")
    return changed

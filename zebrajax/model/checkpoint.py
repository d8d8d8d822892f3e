"""The workdir of one network: Orbax checkpoints, the best checkpoint, the surface encoding.

    {workdir}/checkpoints/{step}/   the newest ``keep`` checkpoints of training
    {workdir}/best/{step}/          the best checkpoint by validation (one kept)
    {workdir}/encoding.npz          the object's surface encoding the network was trained on

A checkpoint at step N holds four items:

- ``variables``: {"params", "batch_stats"} after N steps: all that inference restores;
- ``train``: the rest of the training state ({"step", "opt_state", "hist"}: Adam moments and the
  EMA bit-error histogram); absent in converted workdirs, which hold no optimizer state;
- ``data``: the loader state positioned at batch N; ``config``: the training config (JSON).

Restoring it and continuing reproduces an uninterrupted run exactly.  Orbax finalises a
checkpoint by an atomic rename: a run killed while saving leaves the previous checkpoint intact.

Checkpoints written before this layout hold one ``state`` item (the whole train state, with an
unused ``rng`` field); :func:`restore_variables` and :func:`restore_training` read those too.
"""

from __future__ import annotations

import json
import os

import jax
import orbax.checkpoint as ocp

CHECKPOINTS = "checkpoints"
BEST = "best"  # {workdir}/best: the best checkpoint by validation score (one step kept)
ENCODING_FILE = "encoding.npz"  # the object's surface encoding, copied into each workdir
_LEGACY_STATE = "state"  # the single train-state item of checkpoints before the split


def manager(workdir: str, keep: int = 3, subdir: str = CHECKPOINTS) -> ocp.CheckpointManager:
    """The manager of ``{workdir}/{subdir}`` keeping the ``keep`` newest checkpoints."""
    path = os.path.abspath(os.path.join(workdir, subdir))
    return ocp.CheckpointManager(
        path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))


def save(mngr: ocp.CheckpointManager, step: int, variables: dict, train: dict | None,
         data_state: dict, config: dict, wait: bool = False) -> None:
    """Write checkpoint ``step``: ``variables`` ({"params", "batch_stats"}), ``train`` (the
    optimizer-side state, or None for a network without one), the loader state and config."""
    items = {"variables": ocp.args.StandardSave(variables),
             "data": ocp.args.JsonSave(data_state), "config": ocp.args.JsonSave(config)}
    if train is not None:
        items["train"] = ocp.args.StandardSave(train)
    mngr.save(int(step), args=ocp.args.Composite(**items), force=True)
    if wait:
        mngr.wait_until_finished()


def _step_dir(mngr: ocp.CheckpointManager, step: int) -> str:
    return os.path.join(os.fspath(mngr.directory), str(int(step)))


def _is_legacy(mngr: ocp.CheckpointManager, step: int) -> bool:
    d = _step_dir(mngr, step)
    return os.path.isdir(os.path.join(d, _LEGACY_STATE)) and not os.path.isdir(
        os.path.join(d, "variables"))


def _restore_legacy(mngr: ocp.CheckpointManager, step: int, abstract: dict) -> dict:
    """The fields of ``abstract`` from a legacy ``state`` item (a partial restore)."""
    path = os.path.join(_step_dir(mngr, step), _LEGACY_STATE)
    with ocp.PyTreeCheckpointer() as c:
        out = c.restore(path, args=ocp.args.PyTreeRestore(
            abstract, restore_args=ocp.checkpoint_utils.construct_restore_args(abstract),
            partial_restore=True))
    return jax.tree.map(lambda a, s: jax.device_put(a, s.sharding) if getattr(
        s, "sharding", None) is not None else jax.numpy.asarray(a), out, abstract)


def restore_variables(mngr: ocp.CheckpointManager, abstract_variables: dict,
                      step: int | None = None) -> tuple[int, dict] | None:
    """(step, {"params", "batch_stats"}) of ``step`` (default: the latest), or None without any
    checkpoint.  Reads nothing of the optimizer state."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        return None
    if _is_legacy(mngr, step):
        return step, _restore_legacy(mngr, step, abstract_variables)
    r = mngr.restore(step, args=ocp.args.Composite(
        variables=ocp.args.StandardRestore(abstract_variables)))
    return step, r["variables"]


def restore_training(mngr: ocp.CheckpointManager, abstract_variables: dict,
                     abstract_train: dict, step: int | None = None):
    """(variables, train, data_state, config) of ``step`` (default: the latest), or None without
    any checkpoint."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        return None
    if _is_legacy(mngr, step):
        both = _restore_legacy(mngr, step, {**abstract_variables, **abstract_train})
        r = mngr.restore(step, args=ocp.args.Composite(data=ocp.args.JsonRestore(),
                                                       config=ocp.args.JsonRestore()))
        return ({k: both[k] for k in abstract_variables}, {k: both[k] for k in abstract_train},
                r["data"], r["config"])
    r = mngr.restore(step, args=ocp.args.Composite(
        variables=ocp.args.StandardRestore(abstract_variables),
        train=ocp.args.StandardRestore(abstract_train),
        data=ocp.args.JsonRestore(), config=ocp.args.JsonRestore()))
    return r["variables"], r["train"], r["data"], r["config"]


def read_config(workdir: str, subdir: str = CHECKPOINTS) -> dict | None:
    """The config JSON of the latest checkpoint of a workdir, without restoring arrays."""
    mngr = manager(workdir, subdir=subdir)
    try:
        step = mngr.latest_step()
        if step is None:
            return None
        path = os.path.join(workdir, subdir, str(step), "config", "metadata")
        if os.path.isfile(path):
            with open(path) as f:
                return json.load(f)
        return mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
    finally:
        mngr.close()


def resolve_workdir(path: str) -> str:
    """A training workdir (holding checkpoints/ or best/) from a workdir, its checkpoints/ or
    best/, or a step dir inside them."""
    path = os.path.abspath(os.fspath(path))
    for cand in (path, os.path.dirname(path), os.path.dirname(os.path.dirname(path))):
        if os.path.isdir(os.path.join(cand, CHECKPOINTS)) or os.path.isdir(os.path.join(cand, BEST)):
            return cand
    raise FileNotFoundError(f"no zebrajax checkpoint found at {path} (expected a training workdir "
                            "with checkpoints/, e.g. runs/ycbv/obj_000002)")

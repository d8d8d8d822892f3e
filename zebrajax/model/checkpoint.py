"""The workdir of one network: Orbax checkpoints, the best checkpoint, the surface encoding.

    {workdir}/checkpoints/{step}/   the newest ``keep`` checkpoints of training
    {workdir}/best/{step}/          the best checkpoint by validation (one kept)
    {workdir}/encoding.npz          the object's surface encoding the network was trained on
    {workdir}/encodings/obj_{id:06d}.npz   instead, each object's, for a multi-object network

A training run's folder holds one such workdir per object, ``obj_{id:06d}/`` (the paper's one
network per object), or one for all, ``all_objects/`` (``objects_per_network = "all"``);
:func:`object_network` finds the one that holds an object.

A checkpoint at step N holds four items:

- ``variables``: {"params", "batch_stats"} after N steps: all that inference restores;
- ``train``: the rest of the training state ({"step", "opt_state", "hist"}: Adam moments and the
  EMA bit-error histogram); absent in converted workdirs, which hold no optimizer state;
- ``data``: the loader state positioned at batch N; ``config``: the training config (JSON).

Restoring it and continuing reproduces an uninterrupted run exactly.  Orbax finalises a
checkpoint by an atomic rename: a run killed while saving leaves the previous checkpoint intact.

A damaged newest step (a file missing or truncated by a full disk or a copy) is reported with
its path and the previous intact step is used, with a warning (:func:`restore_variables`,
:func:`restore_training` without an explicit step); an explicit step that cannot be read is an
error naming its path.

Checkpoints written before this layout hold one ``state`` item (the whole train state, with an
unused ``rng`` field); :func:`restore_variables` and :func:`restore_training` read those too.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys

import jax
import orbax.checkpoint as ocp

from zebrajax import storage

CHECKPOINTS = "checkpoints"
BEST = "best"  # {workdir}/best: the best checkpoint by validation score (one step kept)
ENCODING_FILE = "encoding.npz"  # the object's surface encoding, copied into each workdir
ENCODINGS_DIR = "encodings"  # a multi-object network's encodings, obj_{id:06d}.npz each
MULTI_DIR = "all_objects"  # the multi-object network's workdir in a run folder
_LEGACY_STATE = "state"  # the single train-state item of checkpoints before the split


def manager(workdir: str, keep: int = 3, subdir: str = CHECKPOINTS) -> ocp.CheckpointManager:
    """The manager of ``{workdir}/{subdir}`` keeping the ``keep`` newest checkpoints."""
    path = os.path.abspath(os.path.join(workdir, subdir))
    return ocp.CheckpointManager(
        path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))


def save(mngr: ocp.CheckpointManager, step: int, variables: dict, train: dict | None,
         data_state: dict, config: dict, wait: bool = True) -> None:
    """Write checkpoint ``step``: ``variables`` ({"params", "batch_stats"}), ``train`` (the
    optimizer-side state, or None for a network without one), the loader state and config.
    ``wait`` (the default) returns once it is on disk, so that a failed save (a full disk:
    :class:`zebrajax.storage.DiskFull`) stops the run at this step, not at a later one."""
    items = {"variables": ocp.args.StandardSave(variables),
             "data": ocp.args.JsonSave(data_state), "config": ocp.args.JsonSave(config)}
    if train is not None:
        items["train"] = ocp.args.StandardSave(train)
    needed = sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves((variables, train)))
    free = storage.free_bytes(os.fspath(mngr.directory))
    if free is not None and free < needed * 1.05 + 2**20:  # refused before a byte is written
        raise storage.DiskFull(os.fspath(mngr.directory), needed, f"checkpoint {step}")
    with _disk_full(mngr, step, needed):  # the disk filled while this save was writing
        mngr.save(int(step), args=ocp.args.Composite(**items), force=True)
        if wait:
            mngr.wait_until_finished()


@contextlib.contextmanager
def _disk_full(mngr: ocp.CheckpointManager, step: int, needed: int):
    """A save that fails for lack of space: its unfinished folder is removed (the kept steps
    are untouched) and :class:`zebrajax.storage.DiskFull` names the folder and the bytes."""
    try:
        yield
    except Exception as e:  # Orbax may wrap the OSError; look down the chain
        cause, seen = e, set()
        while cause is not None and id(cause) not in seen and not storage.is_disk_full(cause):
            seen.add(id(cause))
            cause = cause.__cause__ or cause.__context__
        if cause is None or id(cause) in seen:
            raise
        remove_unfinished(mngr)
        raise storage.DiskFull(os.fspath(mngr.directory), needed, f"checkpoint {step}") from e


def remove_unfinished(mngr: ocp.CheckpointManager) -> list[str]:
    """Delete the temporary folders of saves that never finished (Orbax renames a finished
    save into place, so these hold nothing a restore reads); returns what was removed."""
    root = os.fspath(mngr.directory)
    gone = []
    for name in os.listdir(root) if os.path.isdir(root) else ():
        if ".orbax-checkpoint-tmp" in name:
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)
            gone.append(os.path.join(root, name))
    return gone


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


class DamagedCheckpoint(ValueError):
    """A checkpoint step that exists but cannot be read."""


def _newest_intact(mngr: ocp.CheckpointManager, step: int | None, restore):
    """``restore(step)`` of ``step``, or without one of the newest step that reads, warning
    about each damaged newer one; None without any checkpoint."""
    if step is not None:
        kept = sorted(mngr.all_steps())
        if step not in kept:
            raise FileNotFoundError(f"{mngr.directory} has no checkpoint of step {step}; it "
                                    f"keeps steps {kept}")
        try:
            return restore(step)
        except Exception as e:  # orbax / tensorstore raise many types for a damaged step
            raise DamagedCheckpoint(f"checkpoint {_step_dir(mngr, step)} cannot be read: "
                                    f"{type(e).__name__}: {str(e)[:300]}") from None
    steps = sorted(mngr.all_steps(), reverse=True)
    if not steps:
        return None
    damaged = []
    for s in steps:
        try:
            out = restore(s)
        except Exception as e:
            damaged.append(_step_dir(mngr, s))
            print(f"warning: checkpoint {_step_dir(mngr, s)} is damaged ({type(e).__name__}: "
                  f"{str(e)[:200]}); trying the previous step", file=sys.stderr)
            continue
        if damaged:
            print(f"warning: using checkpoint {_step_dir(mngr, s)} (step {s}) instead of the "
                  f"damaged {', '.join(damaged)}", file=sys.stderr)
        return out
    raise DamagedCheckpoint(f"no checkpoint of {mngr.directory} can be read (damaged: "
                            f"{', '.join(damaged)})")


def quarantine(mngr: ocp.CheckpointManager, newer_than: int) -> list[str]:
    """Move the step folders newer than ``newer_than`` (damaged ones that a resumed run would
    otherwise collide with) to ``damaged_{step}`` beside them; returns the new paths."""
    moved = []
    for s in sorted(mngr.all_steps()):
        if s > newer_than:
            dst = os.path.join(os.fspath(mngr.directory), f"damaged_{s}")
            os.replace(_step_dir(mngr, s), dst)
            moved.append(dst)
    if moved:
        mngr.reload()
    return moved


def restore_variables(mngr: ocp.CheckpointManager, abstract_variables: dict,
                      step: int | None = None) -> tuple[int, dict] | None:
    """(step, {"params", "batch_stats"}) of ``step`` (default: the newest intact one), or None
    without any checkpoint.  Reads nothing of the optimizer state."""
    return _newest_intact(mngr, step,
                          lambda s: (s, _restore_variables(mngr, abstract_variables, s)))


def _restore_variables(mngr, abstract_variables, step):
    if _is_legacy(mngr, step):
        return _restore_legacy(mngr, step, abstract_variables)
    r = mngr.restore(step, args=ocp.args.Composite(
        variables=ocp.args.StandardRestore(abstract_variables)))
    return r["variables"]


def restore_training(mngr: ocp.CheckpointManager, abstract_variables: dict,
                     abstract_train: dict, step: int | None = None):
    """(variables, train, data_state, config) of ``step`` (default: the newest intact one), or
    None without any checkpoint."""
    return _newest_intact(mngr, step, lambda s: _restore_training(
        mngr, abstract_variables, abstract_train, s))


def _restore_training(mngr, abstract_variables, abstract_train, step):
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


def saved_config(mngr: ocp.CheckpointManager) -> dict | None:
    """The config JSON of the newest step whose config can be read (no arrays are read)."""
    for s in sorted(mngr.all_steps(), reverse=True):
        path = os.path.join(_step_dir(mngr, s), "config", "metadata")
        try:
            with open(path) as f:
                return json.load(f)
        except (OSError, ValueError):
            continue
    return None


def read_config(workdir: str, subdir: str = CHECKPOINTS) -> dict | None:
    """The config JSON of the latest checkpoint of a workdir, without restoring arrays (None
    where the workdir has no such checkpoint folder; nothing is created)."""
    if not os.path.isdir(os.path.join(workdir, subdir)):
        return None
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
        if (os.path.isdir(os.path.join(cand, CHECKPOINTS))
                or os.path.isdir(os.path.join(cand, BEST))):
            return cand
    raise FileNotFoundError(f"{path} holds no zebrajax checkpoint: train it first, or pass the "
                            "workdir that holds checkpoints/")


def object_dir(run_dir: str, obj_id: int) -> str:
    """``{run_dir}/obj_{id:06d}``: a one-object network's workdir."""
    return os.path.join(run_dir, f"obj_{int(obj_id):06d}")


def encoding_path(workdir: str, obj_id: int | None = None) -> str:
    """The encoding of a one-object workdir (``obj_id`` None), or of object ``obj_id`` in a
    multi-object workdir."""
    if obj_id is None:
        return os.path.join(workdir, ENCODING_FILE)
    return os.path.join(workdir, ENCODINGS_DIR, f"obj_{int(obj_id):06d}.npz")


def is_run_dir(path: str) -> bool:
    """A training run's folder: it holds ``obj_XXXXXX/`` or ``all_objects/`` workdirs, and no
    checkpoints of its own."""
    if not os.path.isdir(path) or os.path.isdir(os.path.join(path, CHECKPOINTS)):
        return False
    return os.path.isdir(os.path.join(path, MULTI_DIR)) or any(
        n.startswith("obj_") and os.path.isdir(os.path.join(path, n)) for n in os.listdir(path))


def run_networks(run_dir: str) -> dict[int, str]:
    """{obj_id: the workdir of the network that poses it} for a run folder, sorted by id: the
    objects listed by ``all_objects/``'s saved config (read once), and each ``obj_XXXXXX/``,
    which takes precedence for its object."""
    nets = {}
    multi = os.path.join(run_dir, MULTI_DIR)
    for sub in (CHECKPOINTS, BEST):
        cfg = read_config(multi, sub) if os.path.isdir(os.path.join(multi, sub)) else None
        if cfg:
            nets = {int(o): multi for o in cfg["objects"]}
            break
    for n in os.listdir(run_dir):
        if n.startswith("obj_") and n[4:].isdigit() and os.path.isdir(os.path.join(run_dir, n)):
            nets[int(n[4:])] = os.path.join(run_dir, n)
    return dict(sorted(nets.items()))


def object_network(run_dir: str, obj_id: int) -> str:
    """The workdir, in a run folder, of the network that poses ``obj_id``: ``obj_{id:06d}/``
    (one network per object) or ``all_objects/`` when its config lists the object."""
    net = run_networks(run_dir).get(int(obj_id))
    if net is None:
        raise FileNotFoundError(f"{run_dir} holds no trained network for obj {obj_id}: train "
                                "it with the same --workdir, or pass the run that has it\n"
                                f"(looked for {object_dir(run_dir, obj_id)}/ and a multi-object "
                                f"{MULTI_DIR}/ listing it)")
    return net


def object_encoding_path(run_dir: str, obj_id: int) -> str:
    """The encoding of ``obj_id``'s network in a run folder (either layout)."""
    net = object_network(run_dir, obj_id)
    return encoding_path(net, obj_id if os.path.basename(net) == MULTI_DIR else None)

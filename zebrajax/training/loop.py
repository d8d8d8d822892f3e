"""The training loop: one network per object, or one for all, resumable, with an optional validator.

One network per object (``objects`` in the config), trained in turn, each in
``{workdir}/obj_{id:06d}/`` (the layout of :mod:`zebrajax.model.checkpoint`) with
``metrics.jsonl`` and TensorBoard logs (:mod:`zebrajax.training.logger`); or, with
``objects_per_network = "all"``, one network with a head per object in
``{workdir}/all_objects/``, trained on batches that mix the objects (``object_sampling``), each
sample's ``obj_id`` routing it to its head and its object's histogram row.  Re-running resumes
from the newest checkpoint; a finished object is skipped.  A NaN or inf loss stops the run with
a message; the newest checkpoint (saved before it) is kept.

A collapsed mask is restarted: when the predicted mask is empty at a log step within
``collapse_window`` steps, the code loss has no pixel to learn from and the L1 mask loss's
gradient has vanished (every logit far below 0; observed on LM-O's driller and glue at Adam
2e-3); the attempt is moved to ``obj_XXXXXX/collapsed_{k}/`` and the network starts again from
another initialisation, up to ``collapse_restarts`` times.  A run that never collapses is
unchanged.  The guard watches only the L1 mask loss (``loss.mask_loss = "l1"``, the official):
with ``"bce"`` an empty mask is no fixed point (the gradient on a missed object pixel stays near
-1; measured in benchmarks/mask_collapse.py: driller's masks come back from empty by themselves),
so nothing is restarted.

Validation is injected: ``train_object(..., validator=V)`` calls ``V.due(step)`` after every
step and ``V(step, variables, data_state)`` when due (the evaluation side builds validators,
:mod:`zebrajax.evaluation.validation`; training never imports evaluation or inference).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from zebrajax import storage
from zebrajax import config as config_lib
from zebrajax.data import pipeline, prepare, records
from zebrajax.data.crops import check_method
from zebrajax.data.transforms import TrainTransform
from zebrajax.model import backbone, checkpoint, network, weights
from zebrajax.model.losses import LossConfig
from zebrajax.rendering.synthesis import SynthConfig
from zebrajax.training import logger, resume, sharding
from zebrajax.training import state as state_lib
from zebrajax.training.step import train_step


class TrainingDiverged(RuntimeError):
    """The loss became NaN or inf."""


class MaskCollapsed(RuntimeError):
    """The predicted mask was empty at a log step within ``collapse_window`` steps."""


def empty_masks(metrics: dict, objects=None) -> str:
    """Which predicted masks of a log step's batch are empty ("" if none): the batch's (one
    object), or each object's own (a multi-object network: one object's empty mask is a
    collapse even while the others' keep the pooled fraction above 0)."""
    if objects is None:
        return "the batch" if float(np.asarray(metrics["pred_mask_fraction"])) == 0.0 else ""
    frac = np.asarray(metrics["object_mask_fraction"], np.float64)
    empty = [int(o) for o, f in zip(objects, frac) if np.isfinite(f) and f == 0.0]
    return ", ".join(f"obj {o}" for o in empty)


def check_object_ids(obj_ids, objects, label: str) -> None:
    """Every sample's obj id is one of the network's heads (``objects``): an id outside them would
    otherwise train head 0 (``network.object_index``)."""
    unknown = sorted(set(np.asarray(obj_ids).reshape(-1).tolist()) - {int(o) for o in objects})
    if unknown:
        raise ValueError(f"{label}: the batch holds obj ids {unknown}, which this network has no "
                         f"head for (its objects: {[int(o) for o in objects]})")


COLLAPSED_PREFIX = "collapsed_"  # {obj workdir}/collapsed_{k}/: attempt k, set aside


def attempt_of(workdir: str) -> int:
    """How many collapsed attempts of this network were set aside (0 for a first attempt)."""
    if not os.path.isdir(workdir):
        return 0
    return sum(1 for n in os.listdir(workdir) if n.startswith(COLLAPSED_PREFIX))


def set_aside(workdir: str) -> str:
    """Move a collapsed attempt's files (all but the encoding) to ``collapsed_{k}/``."""
    dst = os.path.join(workdir, f"{COLLAPSED_PREFIX}{attempt_of(workdir)}")
    os.makedirs(dst)
    for name in os.listdir(workdir):
        if name != checkpoint.ENCODING_FILE and not name.startswith(COLLAPSED_PREFIX):
            os.replace(os.path.join(workdir, name), os.path.join(dst, name))
    return dst


def object_workdir(workdir: str, obj_id: int) -> str:
    return checkpoint.object_dir(workdir, obj_id)


def network_workdirs(cfg, workdir: str) -> list[tuple[str, tuple[int, ...]]]:
    """(network workdir, its obj ids) of each network a config trains in the run folder
    ``workdir``: one per object, or ``all_objects/`` for all (``objects_per_network``)."""
    objects = tuple(int(o) for o in cfg.objects)
    if network.num_heads(cfg):
        return [(os.path.join(workdir, checkpoint.MULTI_DIR), objects)]
    return [(object_workdir(workdir, o), (o,)) for o in objects]


def build_data(cfg, obj_ids, progress: bool = True):
    """The infinite batch dataset (grain MapDataset, element k = batch k) of the objects
    ``obj_ids``: one, or several (each split's rows mix them, by ``cfg.object_sampling``).
    ``cfg.loader="records"`` builds (or finds) each instance-record store first."""
    root = cfg.dataset_root
    if not root or not os.path.isdir(root):
        raise FileNotFoundError(f"dataset_root {root!r} is not a folder (set dataset_root=...)")
    sources, sizes = [], []
    use_records = cfg.get("loader", "decode") == "records"
    for split, n in zip(cfg.train_splits, cfg.split_batch):
        if n == 0:
            continue
        indexes = [pipeline.index_split(root, split, int(o), cfg.min_visib_fract,
                                        codes_dir=prepare.labels_dir(cfg, split))
                   for o in obj_ids]
        if use_records:
            reach = records.Reach.from_config(cfg)
            per_object = [records.source(ix, reach, cfg.net.bits, progress) for ix in indexes]
        else:
            per_object = [pipeline.BopSource(ix) for ix in indexes]
        source = (pipeline.ObjectsSource(per_object, cfg.object_sampling) if len(per_object) > 1
                  else per_object[0])
        if cfg.loader_cache_mb > 0 and not use_records:  # the records are read by memory map
            source = pipeline.CachedSource(source, cfg.loader_cache_mb / len(cfg.train_splits))
        sources.append(source)
        sizes.append(int(n))
    return pipeline.make_train_dataset(sources, sizes, TrainTransform.from_config(cfg), cfg.seed)


def keep_encoding(cfg, workdir: str, obj_id: int, multi: bool = False) -> None:
    """Copy the object's surface encoding into the workdir (the predictor reads it from there;
    ``encodings/obj_XXXXXX.npz`` in a multi-object workdir); a resumed run must use the very
    same codes."""
    src = os.path.join(prepare.codes_dir(cfg), f"obj_{obj_id:06d}.npz")
    dst = checkpoint.encoding_path(workdir, obj_id if multi else None)
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"surface encoding not found: {src}")
    if os.path.isfile(dst):
        with open(src, "rb") as a, open(dst, "rb") as b:
            if a.read() != b.read():
                raise ValueError(f"{src} differs from the encoding this run was trained with "
                                 f"({dst}); use a new --workdir or restore the old encoding")
        return
    with open(src, "rb") as f:
        storage.write_bytes(dst, f.read())


def restore_or_init(cfg, mngr, obj_id: int, tx, sharding_, allow_config_change=(),
                    where: str = "", attempt: int = 0):
    """(state, data_state or None): the newest checkpoint of ``mngr``, else a fresh state (a
    resumed or finished run never compiles the initialisation).  A resumed run's saved config
    must agree with ``cfg`` (:func:`zebrajax.training.resume.check`)."""
    saved = checkpoint.saved_config(mngr)
    if saved is not None:  # before any array is read: a changed network is named, not a shape
        for k, (a, b) in resume.check(saved, cfg, allow_config_change, where).items():
            print(f"warning: {where}: resuming with {k} changed from {a!r} to {b!r} "
                  "(--allow-config-change)", file=sys.stderr)
    abstract = state_lib.abstract(cfg, tx, sharding_)
    restored = checkpoint.restore_training(mngr, abstract.variables, abstract.train_items)
    if restored is not None:
        variables, train, data_state, _ = restored
        # Damaged newer steps (skipped with a warning) move aside: training rewrites them.
        for path in checkpoint.quarantine(mngr, int(train["step"])):
            print(f"warning: moved the damaged checkpoint to {path}", file=sys.stderr)
        return state_lib.TrainState.from_items(variables, train), data_state
    rng = jax.random.fold_in(jax.random.key(cfg.seed), obj_id)
    if attempt:  # a restart after a collapsed mask: another initialisation
        rng = jax.random.fold_in(rng, attempt)
    state = jax.jit(partial(state_lib.create, cfg, tx=tx), out_shardings=sharding_)(rng)
    return state, None


def _diverged(label: str, since: int, done: int, mngr, workdir: str) -> TrainingDiverged:
    return TrainingDiverged(
        f"{label}: the loss or a gradient became NaN/inf between step {since} and step "
        f"{done}; the newest checkpoint (step {mngr.latest_step()}) in {workdir} is the last "
        "good state")


def train_object(cfg, workdir: str, obj_id: int, validator=None, progress: bool = True,
                 allow_config_change=()) -> dict:
    """Train (or resume) the network of one object (:func:`train_network` of ``(obj_id,)``)."""
    return train_network(cfg, workdir, (int(obj_id),), validator, progress, allow_config_change)


def _label(obj_ids) -> str:
    return f"obj {obj_ids[0]}" if len(obj_ids) == 1 else f"objs {','.join(map(str, obj_ids))}"


def train_network(cfg, workdir: str, obj_ids, validator=None, progress: bool = True,
                  allow_config_change=()) -> dict:
    """Train (or resume) one network in ``workdir``: of one object (``obj_ids`` = (id,), a
    one-object config), or of all the config's objects (a multi-object config, ``obj_ids`` =
    ``cfg.objects``).  Returns the last logged metrics (with ``best``, the validator's best,
    when there is one)."""
    obj_ids = tuple(int(o) for o in obj_ids)
    multi = bool(network.num_heads(cfg))
    if multi and obj_ids != tuple(int(o) for o in cfg.objects):
        raise ValueError(f"a multi-object network trains all of objects {tuple(cfg.objects)}, "
                         f"got {obj_ids}")
    if not multi and len(obj_ids) != 1:
        raise ValueError(f"objects_per_network='one' trains one object per network, got {obj_ids}")
    label = _label(obj_ids)
    os.makedirs(workdir, exist_ok=True)
    for o in obj_ids:
        keep_encoding(cfg, workdir, o, multi)
    mesh = sharding.make_mesh()
    gbatch = config_lib.batch_size(cfg)
    sharding.check_batch_size(gbatch, mesh)
    repl = sharding.replicated(mesh)
    tx = state_lib.make_optimizer(cfg)
    mngr = checkpoint.manager(workdir, cfg.keep_checkpoints)
    for gone in checkpoint.remove_unfinished(mngr):  # a save stopped by a kill or a full disk
        print(f"removed the unfinished checkpoint {gone}", file=sys.stderr)
    latest = mngr.latest_step()
    if latest is not None and latest >= cfg.num_steps:  # finished (or a converted network)
        mngr.close()
        return {"step": int(latest), "status": "finished"}
    attempt = attempt_of(workdir)
    state, data_state = restore_or_init(cfg, mngr, obj_ids[0], tx, repl, allow_config_change,
                                        workdir, attempt)
    guard = (cfg.collapse_window if attempt < cfg.collapse_restarts
             and cfg.loss.mask_loss == "l1" else 0)
    start = int(state.step)
    cfg_json = json.loads(cfg.to_json())
    it = pipeline.make_train_iterator(build_data(cfg, obj_ids), num_workers=cfg.num_workers)
    if data_state is not None:
        it.set_state(data_state)
    step_fn = jax.jit(partial(train_step, net=network.make_net(cfg),
                              loss_cfg=LossConfig.from_config(cfg), tx=tx, bgr=cfg.input_bgr,
                              seed=int(cfg.seed) + attempt, objects=obj_ids if multi else (),
                              device_color=bool(cfg.augment_color and cfg.augment_on_device)),
                      donate_argnums=(0,), out_shardings=(repl, repl, repl))
    writer = logger.create(workdir, obj_ids if multi else None)
    bar = tqdm(total=cfg.num_steps, initial=start, desc=f"train {label}", unit="step",
               disable=not progress or jax.process_index() != 0, file=sys.stderr,
               dynamic_ncols=True)
    save = lambda: checkpoint.save(mngr, int(state.step), state.variables,  # noqa: E731
                                   state.train_items, it.get_state(), cfg_json)
    all_finite = jnp.ones((), bool)
    last = {}
    t_last, s_last = time.perf_counter(), start
    try:
        for step in range(start, cfg.num_steps):
            host_batch = next(it)
            if multi:
                check_object_ids(host_batch["obj_id"], obj_ids, label)
            if jax.process_count() > 1:  # every host builds batch k; each feeds its own rows
                rows = sharding.process_slice(gbatch)
                host_batch = {k: v[rows] for k, v in host_batch.items()}
            state, metrics, finite = step_fn(state, sharding.to_global(host_batch, mesh))
            all_finite = all_finite & finite
            done = step + 1
            is_log = done % cfg.log_every == 0 or done == cfg.num_steps
            is_ckpt = done % cfg.checkpoint_every == 0 or done == cfg.num_steps
            is_val = validator is not None and validator.due(done)
            if is_log or is_ckpt or is_val:
                if not bool(all_finite):  # checked before any save: bad states are never saved
                    raise _diverged(label, s_last, done, mngr, workdir)
            if is_log:  # the row before the checkpoint: a kill after its save loses no row
                host = jax.device_get(metrics)
                now = time.perf_counter()
                rate = (done - s_last) / max(now - t_last, 1e-9)
                t_last, s_last = now, done
                writer.write(done, host, rate)
                last = {k: float(np.asarray(v)) for k, v in host.items() if np.ndim(v) == 0}
                bar.set_postfix(loss=f"{last['loss']:.4f}", mask=f"{last['mask_loss']:.4f}",
                                code=f"{last['code_loss']:.4f}")
                if guard and done <= guard:
                    empty = empty_masks(host, obj_ids if multi else None)
                    if empty:
                        raise MaskCollapsed(
                            f"{label}: the predicted mask of {empty} is empty at step {done} "
                            f"(attempt {attempt}): the code loss has no pixel, and the L1 mask "
                            "loss's gradient vanishes once every logit is far below 0")
            if is_ckpt:
                save()
            if is_val:
                summary = validator(done, state.variables, it.get_state())
                writer.write_validation(done, summary)
                bar.write(validator.describe(done, summary))
            bar.update()
    except KeyboardInterrupt:
        # Ctrl-C / SIGINT: keep the finished steps (the state is consistent between steps).
        try:
            if bool(all_finite) and int(state.step) > (mngr.latest_step() or 0):
                save()
        finally:
            mngr.wait_until_finished()
        raise
    finally:
        closes = [bar.close, writer.close, mngr.wait_until_finished, mngr.close]
        _close_all(closes + ([validator.close] if validator is not None else []))
    last["step"] = cfg.num_steps
    if validator is not None and validator.best is not None:
        last["best"] = validator.best
    return last


def _close_all(closes) -> None:
    """Run every close; while an error propagates (a full disk, Ctrl-C), one that fails too is a
    warning, so the first error is the one the user sees."""
    failing = sys.exc_info()[1] is not None
    for close in closes:
        try:
            close()
        except Exception as e:  # noqa: BLE001
            if not failing:
                raise
            print(f"warning: while stopping: {type(e).__name__}: {str(e)[:120]}",
                  file=sys.stderr)


def check_sections(cfg) -> None:
    """Build what the config's sections configure, so a bad value is an error before any work
    (each section's checks live in its dataclass)."""
    network.NetConfig.from_config(cfg)
    LossConfig.from_config(cfg)
    SynthConfig.from_config(cfg)
    check_method(cfg.crop_method)
    state_lib.learning_rate(cfg)
    if cfg.backbone_weights:
        backbone.check_net(cfg.net)
        weights.check_spec(cfg.backbone_weights, cfg.net.encoder)


def train_all(cfg, workdir: str, make_validator=None, progress: bool = True,
              allow_config_change=()) -> dict:
    """Prepare the data (process 0), then train every network of the config in turn (one per
    object, or one for all: :func:`network_workdirs`); returns {obj_id: last metrics} (a
    multi-object network's under each of its objects).  ``make_validator(cfg, net_workdir,
    obj_ids)`` gives each network's validator (or None)."""
    check_sections(cfg)
    sharding.maybe_initialize_distributed(cfg.distributed)
    # one writer per run folder (process 0 of a multi-host run writes for all of them)
    lock = (storage.folder_lock(workdir, "train") if jax.process_index() == 0
            else contextlib.nullcontext())
    with lock:
        return _train_all(cfg, workdir, make_validator, progress, allow_config_change)


def _train_all(cfg, workdir, make_validator, progress, allow_config_change) -> dict:
    prepare.check_inputs(cfg)  # local inputs first: the first error names the real problem
    # a download happens now, not after the data work
    weights.resolve(cfg.backbone_weights, encoder=cfg.net.encoder)
    if jax.process_index() == 0:
        prepare.prepare(cfg, progress)
    results = {}
    for wd, obj_ids in network_workdirs(cfg, workdir):
        validator = make_validator(cfg, wd, obj_ids) if make_validator else None
        while True:
            try:
                last = train_network(cfg, wd, obj_ids, validator, progress, allow_config_change)
                break
            except MaskCollapsed as e:
                dst = set_aside(wd)
                print(f"warning: {e}; restarting from another initialisation (the attempt is "
                      f"kept in {dst})", file=sys.stderr)
                if make_validator is not None:
                    validator = make_validator(cfg, wd, obj_ids)
        for o in obj_ids:
            results[o] = last
    return results

"""Training: ``python -m zebrajax.train CONFIG [--workdir DIR] [key=value ...]``.

    python -m zebrajax.train experiments/ycbv.py --workdir runs/ycbv dataset_root=/data/bop/ycbv
    python -m zebrajax.train experiments/quickstart.py          # CPU-sized, synthetic demo data

One network per object (``objects`` in the config), trained in turn, each in
``{workdir}/obj_{id:06d}/`` with its checkpoints (Orbax: train state incl. the EMA histogram,
the data-loader position and the config), ``metrics.jsonl`` and TensorBoard logs (``tb/``).
Re-running the same command resumes from the newest checkpoint; a finished object is skipped.
A NaN or inf loss stops the run with a message; the newest checkpoint (saved before it) is kept.
With ``val_every`` and ``val_split`` set, the network is scored (ADD(-S) recall on GT boxes) every
``val_every`` steps and the best one so far is kept in ``obj_XXXXXX/best/`` with ``best.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from zebrajax import checkpoint, config as config_lib, losses, sharding, train_state

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


class TrainingDiverged(RuntimeError):
    """The loss became NaN or inf."""


def normalize_images(images: jax.Array, bgr: bool = False) -> jax.Array:
    """(B, S, S, 3) uint8 RGB -> float32 normalised with the ImageNet RGB statistics.

    ``bgr=True`` reverses the channels first, reproducing the official input convention (BGR
    pixels normalised with the RGB statistics), for networks trained by the official code.
    """
    x = images.astype(jnp.float32) / 255.0
    if bgr:
        x = x[..., ::-1]
    return (x - IMAGENET_MEAN) / IMAGENET_STD


def train_step(state: train_state.TrainState, batch: dict, *, net, loss_cfg, tx, bgr: bool):
    """One optimisation step (pure).  Returns (new state, metrics, finite flag)."""
    x = normalize_images(batch["image"], bgr)

    def loss_fn(params):
        out, updates = net.apply({"params": params, "batch_stats": state.batch_stats}, x,
                                 train=True, mutable=["batch_stats"])
        loss, aux = losses.zebrapose_loss(out, batch, state.hist, state.step, loss_cfg)
        return loss, (aux, updates["batch_stats"])

    (loss, (aux, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, u: p + u, state.params, updates)
    new = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                        opt_state=opt_state, hist=aux["hist"])
    finite = jnp.isfinite(loss) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
    return new, aux["metrics"], finite


def object_workdir(workdir: str, obj_id: int) -> str:
    return os.path.join(workdir, f"obj_{obj_id:06d}")


def build_data(cfg, obj_id: int):
    """The infinite batch dataset (grain MapDataset, element k = batch k) of one object."""
    from zebrajax import data, prepare, transforms

    root = cfg.dataset_root
    if not root or not os.path.isdir(root):
        raise FileNotFoundError(f"dataset_root {root!r} is not a folder (set dataset_root=...)")
    sources, sizes = [], []
    for split, n in zip(cfg.train_splits, cfg.split_batch):
        if n == 0:
            continue
        index = data.index_split(root, split, obj_id, cfg.min_visib_fract,
                                 codes_dir=prepare.labels_dir(cfg, split))
        source = data.BopSource(index)
        if cfg.loader_cache_mb > 0:
            source = data.CachedSource(source, cfg.loader_cache_mb / len(cfg.train_splits))
        sources.append(source)
        sizes.append(int(n))
    transform = transforms.TrainTransform(
        input_size=cfg.input_size, method=cfg.crop_method, padding=cfg.padding,
        augment_color=cfg.augment_color, zoom_in=cfg.zoom_in,
        zoom_scale=tuple(cfg.zoom_scale), zoom_shift=float(cfg.zoom_shift))
    return data.make_train_dataset(sources, sizes, transform, cfg.seed)


def _drop_partial_line(path: str) -> None:
    """Cut a text file after its last newline (nothing to do for a missing or complete file)."""
    if not os.path.isfile(path):
        return
    with open(path, "rb+") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            f.truncate(data.rfind(b"\n") + 1)


class _Logger:
    """metrics.jsonl + TensorBoard (loss terms, per-bit histogram)."""

    def __init__(self, workdir: str):
        from tensorboardX import SummaryWriter

        path = os.path.join(workdir, "metrics.jsonl")
        _drop_partial_line(path)  # a run killed mid-write leaves half a row
        self.jsonl = open(path, "a")
        self.tb = SummaryWriter(os.path.join(workdir, "tb"))

    def write(self, step: int, metrics: dict, steps_per_s: float) -> None:
        row = {"step": step, "steps_per_s": steps_per_s}
        for k, v in metrics.items():
            v = np.asarray(v)
            row[k] = v.tolist() if v.ndim else float(v)
            if v.ndim == 0:
                self.tb.add_scalar(f"train/{k}", float(v), step)
        for name in ("hist", "bit_error", "weights"):
            vec = np.asarray(metrics[name], np.float64)
            for j, x in enumerate(vec, start=1):
                self.tb.add_scalar(f"{name}/digit_{j:02d}", float(x), step)
        vec = np.asarray(metrics["hist"], np.float64)
        edges = np.arange(1, len(vec) + 1, dtype=np.float64)
        self.tb.add_histogram_raw(  # one bar per bit position: its EMA error rate
            "hist/per_bit", min=1.0, max=float(len(vec)), num=int(len(vec)),
            sum=float(np.sum(edges * vec)), sum_squares=float(np.sum(edges**2 * vec)),
            bucket_limits=edges.tolist(), bucket_counts=vec.tolist(), global_step=step)
        self.jsonl.write(json.dumps(row) + "\n")
        self.jsonl.flush()

    def write_validation(self, step: int, summary: dict) -> None:
        row = {"step": step, "validation": {k: summary[k] for k in VAL_KEYS}}
        for k in VAL_KEYS:
            self.tb.add_scalar(f"val/{k}", float(summary[k]), step)
        self.jsonl.write(json.dumps(row) + "\n")
        self.jsonl.flush()

    def close(self) -> None:
        self.jsonl.close()
        self.tb.close()


VAL_KEYS = ("add_s_recall", "auc_add_s_or_add", "auc_add_s", "instances", "failed")
BEST_FILE = "best.json"  # {step, split, add_s_recall, ...} of the checkpoint in best/


def make_validator(cfg, workdir: str, obj_id: int):
    """``validate(state) -> summary`` (zebrajax.evaluate's per-object summary on up to
    ``val_max_images`` images of ``val_split``, GT boxes), or None when validation is off."""
    if not cfg.val_every:
        return None
    if not cfg.val_split:
        raise ValueError("val_every > 0 needs val_split (a split of dataset_root to score on)")
    split_dir = os.path.join(cfg.dataset_root, cfg.val_split)
    if not os.path.isdir(split_dir):
        raise FileNotFoundError(f"validation split not found: {split_dir} (synthesize it with "
                                "synthetic.val_images > 0, or set val_every=0)")
    import ml_collections

    from zebrajax import encoding as encoding_lib, evaluate, predict

    enc = encoding_lib.load(os.path.join(workdir, predict.ENCODING_FILE))
    vcfg = ml_collections.ConfigDict(cfg.to_dict())
    vcfg.test_split = cfg.val_split

    def validate(state) -> dict:
        variables = {"params": state.params, "batch_stats": state.batch_stats}
        pred = predict.from_variables(cfg, variables, enc, obj_id)
        r = evaluate.evaluate_object(vcfg, obj_id, workdir, pred, pictures=0, progress=False,
                                     use_labels=False, max_images=cfg.val_max_images)
        return r["summary"]

    return validate


def _better(summary: dict, best: dict | None) -> bool:
    """Higher ADD(-S) recall wins; ties go to the higher ADD(-S) AUC."""
    if best is None:
        return True
    key = lambda d: (d["add_s_recall"], d["auc_add_s_or_add"])  # noqa: E731
    return key(summary) > key(best)


def _write_json_atomic(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def _keep_encoding(cfg, workdir: str, obj_id: int) -> None:
    """Copy the object's surface encoding into the workdir (the predictor reads it from there);
    a resumed run must use the very same codes."""
    import shutil

    from zebrajax import predict, prepare

    src = os.path.join(prepare.codes_dir(cfg), f"obj_{obj_id:06d}.npz")
    dst = os.path.join(workdir, predict.ENCODING_FILE)
    if not os.path.isfile(src):
        raise FileNotFoundError(f"surface encoding not found: {src}")
    if os.path.isfile(dst):
        with open(src, "rb") as a, open(dst, "rb") as b:
            if a.read() != b.read():
                raise ValueError(f"{src} differs from the encoding this run was trained with "
                                 f"({dst}); use a new --workdir or restore the old encoding")
        return
    shutil.copyfile(src, dst + ".tmp")
    os.replace(dst + ".tmp", dst)


def train_object(cfg, workdir: str, obj_id: int, progress: bool = True) -> dict:
    """Train (or resume) the network of one object.  Returns the last logged metrics."""
    from tqdm import tqdm

    from zebrajax import data

    os.makedirs(workdir, exist_ok=True)
    _keep_encoding(cfg, workdir, obj_id)
    mesh = sharding.make_mesh()
    gbatch = config_lib.batch_size(cfg)
    sharding.check_batch_size(gbatch, mesh)
    repl = sharding.replicated(mesh)
    tx = train_state.make_optimizer(cfg)
    net = train_state.make_net(cfg)
    loss_cfg = train_state.loss_config(cfg)
    mngr = checkpoint.manager(workdir, cfg.keep_checkpoints)
    data_state = None
    restored = checkpoint.restore(mngr, train_state.abstract(cfg, tx, repl))
    if restored is not None:
        state, data_state, _ = restored
    else:  # a fresh run: initialise (a resumed or finished one never compiles the init)
        rng = jax.random.fold_in(jax.random.key(cfg.seed), obj_id)
        state = jax.jit(partial(train_state.create, cfg, tx=tx), out_shardings=repl)(rng)
    start = int(state.step)
    cfg_json = json.loads(cfg.to_json())
    if start >= cfg.num_steps:
        mngr.close()
        return {"step": start, "status": "finished"}

    dataset = build_data(cfg, obj_id)
    it = data.make_train_iterator(dataset, num_workers=cfg.num_workers)
    if data_state is not None:
        it.set_state(data_state)
    validate = make_validator(cfg, workdir, obj_id)
    best_path = os.path.join(workdir, BEST_FILE)
    best = None
    if validate is not None and os.path.isfile(best_path):
        with open(best_path) as f:
            best = json.load(f)
    best_mngr = checkpoint.manager(workdir, keep=1, subdir=checkpoint.BEST) if validate else None
    step_fn = jax.jit(partial(train_step, net=net, loss_cfg=loss_cfg, tx=tx, bgr=cfg.input_bgr),
                      donate_argnums=(0,), out_shardings=(repl, repl, repl))
    logger = _Logger(workdir)
    bar = tqdm(total=cfg.num_steps, initial=start, desc=f"train obj {obj_id}", unit="step",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    all_finite = jnp.ones((), bool)
    last = {}
    t_last, s_last = time.perf_counter(), start
    try:
        for step in range(start, cfg.num_steps):
            host_batch = next(it)
            if jax.process_count() > 1:  # every host builds batch k; each feeds its own rows
                rows = sharding.process_slice(gbatch)
                host_batch = {k: v[rows] for k, v in host_batch.items()}
            batch = sharding.to_global(host_batch, mesh)
            state, metrics, finite = step_fn(state, batch)
            all_finite = all_finite & finite
            done = step + 1
            is_log = done % cfg.log_every == 0 or done == cfg.num_steps
            is_ckpt = done % cfg.checkpoint_every == 0 or done == cfg.num_steps
            if is_log or is_ckpt:
                if not bool(all_finite):  # checked before any save: bad states are never saved
                    raise TrainingDiverged(
                        f"obj {obj_id}: the loss or a gradient became NaN/inf between step "
                        f"{s_last} and step {done}; the newest checkpoint "
                        f"(step {mngr.latest_step()}) in {workdir} is the last good state")
                if is_ckpt:
                    checkpoint.save(mngr, done, state, it.get_state(), cfg_json)
                if is_log:
                    host = jax.device_get(metrics)
                    now = time.perf_counter()
                    rate = (done - s_last) / max(now - t_last, 1e-9)
                    t_last, s_last = now, done
                    logger.write(done, host, rate)
                    last = {k: float(np.asarray(v)) for k, v in host.items() if np.ndim(v) == 0}
                    bar.set_postfix(loss=f"{last['loss']:.4f}", mask=f"{last['mask_loss']:.4f}",
                                    code=f"{last['code_loss']:.4f}")
            if validate is not None and (done % cfg.val_every == 0 or done == cfg.num_steps):
                if not bool(all_finite):
                    raise TrainingDiverged(f"obj {obj_id}: the loss or a gradient became NaN/inf "
                                           f"before step {done}; not validated")
                summary = validate(state)
                logger.write_validation(done, summary)
                if _better(summary, best):
                    # The checkpoint first, then best.json: best.json never names a missing step.
                    checkpoint.save(best_mngr, done, state, it.get_state(), cfg_json, wait=True)
                    best = {"step": done, "split": cfg.val_split,
                            **{k: summary[k] for k in VAL_KEYS}}
                    _write_json_atomic(best_path, best)
                bar.write(f"step {done}: validation ADD(-S) {summary['add_s_recall']:.1%} on "
                          f"{summary['instances']} instances of {cfg.val_split} (best "
                          f"{best['add_s_recall']:.1%} at step {best['step']})")
            bar.update()
    except KeyboardInterrupt:
        # Ctrl-C / SIGINT: keep the finished steps (the state is consistent between steps).
        try:
            if bool(all_finite) and int(state.step) > (mngr.latest_step() or 0):
                checkpoint.save(mngr, int(state.step), state, it.get_state(), cfg_json)
        finally:
            mngr.wait_until_finished()
        raise
    finally:
        bar.close()
        logger.close()
        mngr.wait_until_finished()
        mngr.close()
        if best_mngr is not None:
            best_mngr.wait_until_finished()
            best_mngr.close()
    last["step"] = cfg.num_steps
    if best is not None:
        last["best"] = best
    return last


def train_and_evaluate(cfg, workdir: str, progress: bool = True) -> dict:
    """Train every object of the config in turn; returns {obj_id: last metrics}."""
    from zebrajax import prepare

    sharding.maybe_initialize_distributed(cfg.distributed)
    if jax.process_index() == 0:
        prepare.prepare(cfg, progress)
    results = {}
    for obj_id in cfg.objects:
        results[int(obj_id)] = train_object(cfg, object_workdir(workdir, int(obj_id)), int(obj_id),
                                            progress)
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.train", description=__doc__.split("\n\n")[0])
    p.add_argument("config", help="experiment file with get_config(), e.g. experiments/ycbv.py")
    p.add_argument("overrides", nargs="*", help="key=value overrides, e.g. num_steps=1000")
    p.add_argument("--workdir", default=None, help="output folder (default runs/<config name>)")
    p.add_argument("--config-arg", default=None, help="argument passed to get_config(arg)")
    args = p.parse_intermixed_args(argv)  # options may come before or after the overrides
    try:
        cfg = config_lib.load(args.config, args.overrides, args.config_arg)
    except (KeyError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    workdir = args.workdir or os.path.join("runs", os.path.splitext(os.path.basename(args.config))[0])
    try:
        results = train_and_evaluate(cfg, workdir)
    except (TrainingDiverged, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"workdir": workdir, "objects": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

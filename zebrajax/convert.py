"""Official ZebraPose checkpoints -> zebrajax workdirs.

    python -m zebrajax.convert --from-pytorch lmo_obj1.pth --out runs/official/obj_000001 \\
        [--obj-id 1] [--codes obj_000001.npz | Class_CorresPoint000001.txt] [key=value ...]

Reads a PyTorch ``BinaryCodeNet`` state dict (every key and shape is listed in
``../shared/reference/official_state_dict.tsv``): the published files are ``torch.save``d dicts
holding ``model_state_dict``, ``optimizer_state_dict``, ``iteration_step`` and ``best_score``; a
bare state dict, a ``module.`` (DataParallel) prefix, ``.safetensors`` and ``.npz`` files work too
(see :func:`zebrajax.backbone.read_state_dict`; only ``.pth`` needs PyTorch).  The network size
(width, blocks, code length, radix-ablation head) is read from the tensor shapes; every key and
shape is then checked against that zebrajax network, the aliases (``resnet_layer_{1,2,3}``) must
equal the tensors they alias, and the errors name the file and the key.

The output folder looks like a training workdir that :func:`zebrajax.predict.load` opens:

- ``checkpoints/<step>/``: an Orbax checkpoint (the weights and BatchNorm statistics; a fresh
  Adam state - the official optimizer state is not converted) at ``step`` = the official
  ``iteration_step`` (0 for a bare state dict), with a config whose ``num_steps`` is that step,
  so ``zebrajax.train`` treats the workdir as finished;
- the config: ``zebrajax.config.base()`` with the network read from the weights, ``objects =
  (obj_id,)`` and **``input_bgr = True``**: the official network was fed BGR crops normalised
  with the RGB ImageNet statistics (zebrapose-reference §4.2), and the predictor reproduces
  that.  ``key=value`` overrides set other fields, e.g. ``crop_method=crop_resize`` for the
  paper checkpoints (the BOP ones used ``crop_square_resize``, the default);
- ``encoding.npz`` when ``--codes`` is given: a zebrajax encoding ``.npz``, or the official
  lookup table ``Class_CorresPointXXXXXX.txt`` (see :func:`read_official_codes`).  An official
  model predicts the *official* codes, so poses need the official table (or an encoding made
  with the same splits); a zebrajax encoding of the same mesh has different codes.  Without
  ``--codes`` the predictor gives :meth:`~zebrajax.predict.Predictor.raw_outputs` only and
  ``predict()`` says what is missing;
- ``converted.json``: where the weights came from (path, sha256, iteration_step, best_score).

The object id: ``--obj-id``, else the ``obj_XXXXXX`` name of ``--out``, else 0 (unknown).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import shutil
import sys
import warnings

import numpy as np

from zebrajax import backbone, interop, model

CONVERTED_FILE = "converted.json"
read_state_dict = backbone.read_state_dict  # .pth / .safetensors / .npz -> (state dict, meta)

_HEAD = "net.aspp.conv_1x1_4.weight"  # binary net: 1 mask + bits code channels
_HEAD_CODE = "net.aspp.conv_1x1_4_code.weight"  # radix ablation: n_digits * radix channels
_STEM = "net.resnet.resnet.0.weight"
_STAGES = ("net.resnet.resnet.4.", "net.resnet.resnet.5.", "net.resnet.layer4.",
           "net.resnet.layer5.")  # layer1, layer2, layer4, layer5
_ABLATION_BITS = 16  # the official radix ablations all code 16 bits (r^d = 65536)


# --------------------------------------------------------------------------------------------
# State dict -> zebrajax variables.
# --------------------------------------------------------------------------------------------


def _canonical_shapes(state_dict: dict) -> dict[str, tuple[int, ...]]:
    out = {}
    for k, v in state_dict.items():
        out.setdefault(interop.canonical(k), tuple(np.shape(v)))
    return out


def infer_net_config(state_dict: dict, path: str = "<state dict>") -> model.NetConfig:
    """The :class:`zebrajax.model.NetConfig` whose tensors the official ``state_dict`` holds:
    the base width from the stem, the block counts from the stage indices, and the code length
    and radix from the head (``conv_1x1_4``: 1 + bits channels; the radix ablation's
    ``conv_1x1_4_code``: (16 / log2 r) * r channels).  Raises ValueError naming ``path``."""
    shapes = _canonical_shapes(state_dict)
    if _STEM not in shapes:
        hint = ""
        if "conv1.weight" in state_dict:
            hint = " (it looks like a torchvision ResNet: use it as config backbone_weights)"
        elif any("efficientnet" in k or "_blocks" in k for k in state_dict):
            hint = " (the EfficientNet variant is not supported)"
        raise ValueError(f"{path}: no {_STEM} (nor its alias net.resnet.resnet_layer_1.0.weight):"
                         f" not a ResNet-34 ZebraPose BinaryCodeNet state dict{hint}")
    width = shapes[_STEM][0]
    blocks = []
    for prefix in _STAGES:
        ids = {int(m.group(1)) for k in shapes
               if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))}
        if not ids:
            raise ValueError(f"{path}: no {prefix}* tensors: not a ZebraPose BinaryCodeNet")
        blocks.append(max(ids) + 1)
    if _HEAD in shapes:
        bits, radix = shapes[_HEAD][0] - 1, 2
    elif _HEAD_CODE in shapes:
        channels, radix = shapes[_HEAD_CODE][0], None
        for r in (4, 16, 256):
            if _ABLATION_BITS // int(math.log2(r)) * r == channels:
                radix = r
        if radix is None:
            raise ValueError(f"{path}: {_HEAD_CODE} has {channels} output channels, which fits "
                             f"no radix 4, 16 or 256 code of {_ABLATION_BITS} bits")
        bits = _ABLATION_BITS
    else:
        raise ValueError(f"{path}: no head {_HEAD} (or {_HEAD_CODE}): not a ZebraPose "
                         "BinaryCodeNet state dict")
    cfg = model.NetConfig(bits=int(bits), radix=int(radix), base_width=int(width),
                          blocks=tuple(int(b) for b in blocks))
    try:
        cfg.num_digits  # noqa: B018  (the property raises for an impossible bits / radix pair)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return cfg



def template_variables(net_cfg: model.NetConfig, input_size: int = 256):
    """Shapes (ShapeDtypeStructs) of the {"params", "batch_stats"} of the network."""
    import jax

    net = model.ZebraPoseNet(net_cfg)
    return jax.eval_shape(lambda k: model.init_variables(net, k, input_size), jax.random.key(0))


def expected_shapes(template) -> dict[str, tuple[int, ...]]:
    """{official canonical key: shape in the PyTorch layout} of every variable of ``template``."""
    out = {}
    for collection in ("params", "batch_stats"):
        for path, value in interop.flatten(dict(template.get(collection, {}))):
            shape = tuple(value.shape)
            if path[-1] == "kernel":  # Flax (kh, kw, in, out) -> PyTorch (out, in, kh, kw)
                shape = (shape[3], shape[2], shape[0], shape[1])
            out[interop.official_name(collection, path)] = shape
    return out


def check_state_dict(state_dict: dict, expected: dict, path: str = "<state dict>") -> dict:
    """Check every key and shape of an official ``state_dict`` against ``expected``
    (:func:`expected_shapes`) and return it keyed by canonical names, without the
    ``num_batches_tracked`` counters.

    Aliases (``net.resnet.resnet_layer_{1,2,3}.*``, the same modules as ``net.resnet.resnet.*``)
    are optional but, when present, must equal their canonical tensor.  Raises ValueError
    naming ``path`` and the keys that are unknown, missing, mis-shaped or inconsistent."""
    bn_modules = {k[: -len(".running_mean")] for k in expected if k.endswith(".running_mean")}
    out, errors, unknown = {}, [], []
    for key, value in state_dict.items():
        canon = interop.canonical(key)
        if canon.endswith(".num_batches_tracked"):
            if canon[: -len(".num_batches_tracked")] not in bn_modules:
                unknown.append(key)
            continue
        if canon not in expected:
            unknown.append(key)
            continue
        arr = np.asarray(value)
        if arr.shape != expected[canon]:
            errors.append(f"{key} has shape {arr.shape}, the network expects {expected[canon]}")
            continue
        if canon in out:
            if not np.array_equal(out[canon], arr):
                errors.append(f"{key} differs from {canon}, which it aliases")
            continue
        out[canon] = arr
    missing = sorted(set(expected) - {interop.canonical(k) for k in state_dict})
    if missing:
        errors.append(f"missing {', '.join(missing[:8])}" + (
            f" ... ({len(missing)} in all)" if len(missing) > 8 else ""))
    if unknown:
        errors.append(f"unknown keys {', '.join(unknown[:8])}" + (
            f" ... ({len(unknown)} in all)" if len(unknown) > 8 else ""))
    if errors:
        raise ValueError(f"{path}: does not fit the zebrajax network: " + "; ".join(errors))
    return out


def variables_from_state_dict(state_dict: dict, path: str = "<state dict>",
                              net_cfg: model.NetConfig | None = None):
    """(variables, net_cfg): Flax {"params", "batch_stats"} (NumPy arrays) of the official
    ``state_dict`` (keys as in ``official_state_dict.tsv``; aliases and ``num_batches_tracked``
    allowed), for ``net_cfg`` (default: :func:`infer_net_config`)."""
    net_cfg = net_cfg or infer_net_config(state_dict, path)
    template = template_variables(net_cfg)
    checked = check_state_dict(state_dict, expected_shapes(template), path)
    zeros = {c: interop.unflatten({p: np.zeros(v.shape, v.dtype) for p, v in interop.flatten(dict(t))})
             for c, t in template.items()}  # from_official wants arrays (for the dtypes)
    return interop.from_official(checked, zeros), net_cfg



# --------------------------------------------------------------------------------------------
# Surface codes.
# --------------------------------------------------------------------------------------------


def read_official_codes(path: str | os.PathLike):
    """A :class:`zebrajax.encoding.SurfaceEncoding` from the official lookup table
    ``Class_CorresPointXXXXXX.txt`` (header ``classes radix bits``, then ``id x y z`` mm lines;
    zebrapose-reference §2.4).

    The encoding holds the table only (no mesh: ``vertices``/``faces`` are empty), enough for
    the predictor.  ``centers_bits`` is the table; a class without a 3D point (``nan`` in the
    file: a class with no face) takes the point of its shortest-coarser prefix that has one,
    instead of the official model origin.  ``centers_j`` (fewer bits, ``ignore_bits``) is the
    unweighted mean of its leaves' points, as the official ``--ignore_bit`` tables, skipping
    NaN leaves.
    """
    from zebrajax import encoding as encoding_lib

    path = os.fspath(path)
    try:
        with open(path) as f:
            lines = [ln.split() for ln in f if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the official code table ({e})") from e
    try:
        total, radix, bits = (int(x) for x in lines[0][:3])
        rows = [(int(float(p[0])), float(p[1]), float(p[2]), float(p[3])) for p in lines[1:]]
    except (IndexError, ValueError) as e:
        raise ValueError(f"{path}: not an official Class_CorresPoint table: expected a "
                         "'classes radix bits' header and 'id x y z' lines") from e
    if radix != 2 or total != 2**bits:
        raise ValueError(f"{path}: header says {total} classes, radix {radix}, {bits} bits; "
                         "expected radix 2 and 2**bits classes")
    leaves = np.full((total, 3), np.nan)
    for cid, x, y, z in rows:
        if not 0 <= cid < total:
            raise ValueError(f"{path}: class id {cid} outside [0, {total})")
        leaves[cid] = (x, y, z)
    centers = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of an all-NaN group
        for j in range(1, bits + 1):
            centers.append(np.nanmean(leaves.reshape(2**j, -1, 3), axis=1))
    if np.isnan(centers[0]).any():
        raise ValueError(f"{path}: a first-level half of the codes has no 3D point at all")
    for j in range(1, bits):  # fill empty prefixes from their parent, top-down
        parent = np.repeat(centers[j - 1], 2, axis=0)
        centers[j] = np.where(np.isnan(centers[j]), parent, centers[j])
    return encoding_lib.SurfaceEncoding(
        vertices=np.zeros((0, 3), np.float32), faces=np.zeros((0, 3), np.int32),
        vertex_codes=np.zeros((0,), np.uint32), face_codes=np.zeros((0,), np.uint32),
        centers=tuple(c.astype(np.float32) for c in centers), bits=bits, seed=-1,
        source=os.path.abspath(path))


def read_codes(path: str | os.PathLike):
    """The surface encoding in ``path``: a zebrajax ``.npz`` or an official ``.txt`` table."""
    from zebrajax import encoding as encoding_lib

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: codes file not found")
    if path.lower().endswith(".txt"):
        return read_official_codes(path)
    return encoding_lib.load(path)


# --------------------------------------------------------------------------------------------
# The workdir.
# --------------------------------------------------------------------------------------------


def make_config(net_cfg: model.NetConfig, obj_id: int, step: int = 0, overrides=(),
                name: str = "converted"):
    """The training config of a converted network: ``zebrajax.config.base()`` with the
    network of ``net_cfg``, ``objects = (obj_id,)``, ``input_bgr = True`` (the official input
    convention), ``num_steps = step`` (finished), then ``key=value`` ``overrides``."""
    from zebrajax import config as config_lib
    from zebrajax import train_state

    cfg = config_lib.base()
    cfg.name = name
    cfg.objects = (int(obj_id),)
    cfg.net.bits = net_cfg.bits
    cfg.net.radix = net_cfg.radix
    cfg.net.base_width = net_cfg.base_width
    cfg.net.blocks = tuple(net_cfg.blocks)
    cfg.loss.hist_weighting = net_cfg.radix == 2  # the official ablations ran without it
    cfg.input_bgr = True
    cfg.backbone_weights = ""
    cfg.num_steps = int(step)
    config_lib.apply_overrides(cfg, list(overrides))
    config_lib.validate(cfg)
    got = train_state.net_config(cfg)
    if (got.bits, got.radix, got.base_width, got.blocks) != (
            net_cfg.bits, net_cfg.radix, net_cfg.base_width, tuple(net_cfg.blocks)):
        raise ValueError(f"overrides change the network ({got}); the weights fix it to {net_cfg}")
    return cfg


def _sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def write_workdir(out: str, variables, cfg, step: int = 0, codes: str | None = None,
                  provenance: dict | None = None) -> str:
    """Write ``variables`` ({"params", "batch_stats"}) as a finished zebrajax workdir ``out``
    (which must be empty or absent) that :func:`zebrajax.predict.load` opens."""
    import jax
    import jax.numpy as jnp

    from zebrajax import checkpoint, encoding as encoding_lib, losses, predict, train_state

    out = os.path.abspath(os.fspath(out))
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise FileExistsError(f"{out}: --out must be a new or empty folder")
    enc = None
    if codes:
        enc = read_codes(codes)
        if enc.bits != cfg.net.bits:
            raise ValueError(f"{codes}: {enc.bits}-bit codes, the network has {cfg.net.bits}")
    os.makedirs(out, exist_ok=True)
    tx = train_state.make_optimizer(cfg)
    params = jax.tree.map(jnp.asarray, variables["params"])
    state = train_state.TrainState(
        step=jnp.asarray(step, jnp.int32), params=params,
        batch_stats=jax.tree.map(jnp.asarray, variables["batch_stats"]),
        opt_state=tx.init(params), hist=losses.init_hist(train_state.loss_config(cfg)),
        rng=jax.random.key_data(jax.random.key(int(cfg.seed))))
    abstract = train_state.abstract(cfg, tx)  # what predict.load will restore into
    if jax.tree.structure(abstract) != jax.tree.structure(state) or any(
            (a.shape, a.dtype) != (b.shape, b.dtype)
            for a, b in zip(jax.tree.leaves(abstract), jax.tree.leaves(state))):
        raise AssertionError("converted state does not match train_state.abstract")  # a bug
    cfg_json = json.loads(cfg.to_json())
    mngr = checkpoint.manager(out, keep=1)
    try:
        checkpoint.save(mngr, int(step), state, {"converted": True}, cfg_json, wait=True)
    finally:
        mngr.close()
    if enc is not None:
        dst = os.path.join(out, predict.ENCODING_FILE)
        if codes.lower().endswith(".npz"):
            shutil.copyfile(codes, dst)  # byte-identical, as training workdirs keep it
        else:
            encoding_lib.save(enc, dst)
    with open(os.path.join(out, CONVERTED_FILE), "w") as f:
        json.dump(dict(provenance or {}, step=int(step), codes=os.path.abspath(codes) if codes
                       else None, input_bgr=bool(cfg.input_bgr)), f, indent=1)
    return out


def _obj_id(out: str, obj_id: int | None) -> int:
    m = re.fullmatch(r"obj_(\d+)", os.path.basename(os.path.normpath(out)))
    if obj_id is None:
        return int(m.group(1)) if m else 0
    if m and int(m.group(1)) != obj_id:
        raise ValueError(f"--obj-id {obj_id} disagrees with the folder name {m.group(0)} of "
                         f"{out} (zebrajax.predict.load takes the id from the name)")
    return int(obj_id)


def convert(src: str, out: str, obj_id: int | None = None, codes: str | None = None,
            overrides=()) -> dict:
    """Convert the official checkpoint ``src`` into the workdir ``out``; returns a summary."""
    src = os.fspath(src)
    sd, meta = read_state_dict(src)
    variables, net_cfg = variables_from_state_dict(sd, src)
    step = meta.get("iteration_step", 0)
    step = int(step) if isinstance(step, (int, float)) and step >= 0 else 0
    oid = _obj_id(out, obj_id)
    cfg = make_config(net_cfg, oid, step, overrides,
                      name=f"converted_{os.path.splitext(os.path.basename(src))[0]}")
    provenance = {"source": os.path.abspath(src), "sha256": _sha256(src),
                  "checkpoint_fields": dict(meta)}
    workdir = write_workdir(out, variables, cfg, step, codes, provenance)
    return {"workdir": workdir, "obj_id": oid, "step": step, "net": {
        "bits": net_cfg.bits, "radix": net_cfg.radix, "base_width": net_cfg.base_width,
        "blocks": list(net_cfg.blocks)}, "input_bgr": bool(cfg.input_bgr),
        "crop_method": cfg.crop_method, "codes": bool(codes),
        "best_score": meta.get("best_score")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.convert",
                                description="Convert an official ZebraPose checkpoint into a "
                                            "zebrajax workdir for zebrajax.predict.load.")
    p.add_argument("--from-pytorch", required=True, metavar="FILE",
                   help="official BinaryCodeNet checkpoint or state dict "
                        "(.pth, .safetensors, .npz)")
    p.add_argument("--out", required=True, metavar="DIR", help="new workdir to write")
    p.add_argument("--obj-id", type=int, default=None,
                   help="BOP object id (default: from an obj_XXXXXX --out name, else 0)")
    p.add_argument("--codes", default=None, metavar="FILE",
                   help="the object's codes: zebrajax encoding .npz or official "
                        "Class_CorresPointXXXXXX.txt (needed for poses, not for raw outputs)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value, e.g. "
                                                "crop_method=crop_resize")
    args = p.parse_intermixed_args(argv)
    try:
        summary = convert(args.from_pytorch, args.out, args.obj_id, args.codes, args.overrides)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

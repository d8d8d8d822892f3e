"""Official ZebraPose checkpoints -> zebrajax workdirs.

    python -m zebrajax.convert --from-pytorch lmo_obj1.pth --out runs/official/obj_000001 \\
        [--obj-id 1] [--codes obj_000001.npz | Class_CorresPoint000001.txt] [key=value ...]

Reads a PyTorch ``BinaryCodeNet`` state dict (every key and shape is listed in
``../shared/reference/official_state_dict.tsv``): the published files are ``torch.save``d dicts
holding ``model_state_dict``, ``optimizer_state_dict``, ``iteration_step`` and ``best_score``; a
bare state dict, a ``module.`` (DataParallel) prefix, ``.safetensors`` and ``.npz`` files work too
(see :func:`zebrajax.model.backbone.read_state_dict`).  None of them needs PyTorch: ``.pth`` files
are read by the restricted unpickler :mod:`zebrajax.model.pth`, which runs no code from them.  The
network size (width, blocks, code length, radix-ablation head) is read from the tensor shapes;
every key and shape is then checked against that zebrajax network, the aliases
(``resnet_layer_{1,2,3}``) must equal the tensors they alias, and the errors name the file and
the key.

The output folder looks like a training workdir that :func:`zebrajax.predict.load` opens:

- ``checkpoints/<step>/``: an Orbax checkpoint of the weights and BatchNorm statistics only (no
  optimizer state: the official one is not converted, and none is made up) at ``step`` = the
  official ``iteration_step`` (0 for a bare state dict), with a config whose ``num_steps`` is that
  step, so ``zebrajax.train`` treats the workdir as finished;
- the config: ``zebrajax.config.base()`` with the network read from the weights, ``objects =
  (obj_id,)`` and **``input_bgr = True``**: the official network was fed BGR crops normalised
  with the RGB ImageNet statistics, and the predictor reproduces that.  ``key=value`` overrides
  set other fields, e.g. ``crop_method=crop_resize`` for the paper checkpoints (the BOP ones used
  ``crop_square_resize``, the default);
- ``encoding.npz`` when ``--codes`` is given: a zebrajax encoding ``.npz``, or the official
  lookup table ``Class_CorresPointXXXXXX.txt`` (see
  :func:`zebrajax.surface.official.read_official_codes`).  An official model predicts the
  *official* codes, so poses need the official table (or an encoding made with the same splits);
  a zebrajax encoding of the same mesh has different codes.  Without ``--codes`` the predictor
  gives :meth:`~zebrajax.predict.Predictor.raw_outputs` only and ``predict()`` says what is
  missing;
- ``converted.json``: where the weights came from (path, sha256, iteration_step, best_score).

The object id: ``--obj-id``, else the ``obj_XXXXXX`` name of ``--out``, else 0 (unknown).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import re
import sys

import jax
import jax.numpy as jnp

from zebrajax import config as config_lib
from zebrajax import storage
from zebrajax.model import checkpoint, network
from zebrajax.model.backbone import read_state_dict
from zebrajax.model.official import variables_from_state_dict
from zebrajax.surface import encoding as encoding_lib
from zebrajax.surface import official as official_codes

CONVERTED_FILE = "converted.json"

def make_config(net_cfg: network.NetConfig, obj_id: int, step: int = 0, overrides=(),
                name: str = "converted"):
    """The training config of a converted network: ``zebrajax.config.base()`` with the
    network of ``net_cfg``, ``objects = (obj_id,)``, ``input_bgr = True`` (the official input
    convention), ``num_steps = step`` (finished), then ``key=value`` ``overrides``."""
    cfg = config_lib.base()
    cfg.name = name
    cfg.objects = (int(obj_id),)
    for k, v in dataclasses.asdict(net_cfg).items():
        if k != "heads":  # not a net key: official checkpoints are one-object networks
            cfg.net[k] = v
    cfg.loss.hist_weighting = net_cfg.radix == 2  # the official ablations ran without it
    cfg.input_bgr = True
    cfg.backbone_weights = ""
    cfg.num_steps = int(step)
    config_lib.apply_overrides(cfg, list(overrides))
    config_lib.validate(cfg)
    got = network.NetConfig.from_config(cfg)
    if got != net_cfg:
        raise ValueError(f"overrides change the network ({got}); the weights fix it to {net_cfg}")
    return cfg


def _sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def write_workdir(out: str, variables, cfg, step: int = 0, codes: str | None = None,
                  provenance: dict | None = None) -> str:
    """Write ``variables`` ({"params", "batch_stats"}) as a finished zebrajax workdir ``out``
    (which must be empty or absent) that :func:`zebrajax.predict.load` opens."""
    out = os.path.abspath(os.fspath(out))
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise FileExistsError(f"{out}: --out must be a new or empty folder")
    enc = None
    if codes:
        enc = official_codes.read_codes(codes)
        if enc.bits != cfg.net.bits:
            raise ValueError(f"{codes}: {enc.bits}-bit codes, the network has {cfg.net.bits}")
    abstract = network.abstract_variables(network.make_net(cfg), cfg.input_size)
    variables = {c: jax.tree.map(jnp.asarray, dict(variables[c]))
                 for c in ("params", "batch_stats")}
    if jax.tree.structure(abstract) != jax.tree.structure(variables) or any(
            (a.shape, a.dtype) != (b.shape, b.dtype)
            for a, b in zip(jax.tree.leaves(abstract), jax.tree.leaves(variables))):
        raise AssertionError("converted variables do not match the network")  # a bug
    os.makedirs(out, exist_ok=True)
    mngr = checkpoint.manager(out, keep=1)
    try:  # the variables only: a converted network has no optimizer state to resume
        checkpoint.save(mngr, int(step), variables, None, {"converted": True},
                        json.loads(cfg.to_json()), wait=True)
    finally:
        mngr.close()
    if enc is not None:
        dst = os.path.join(out, checkpoint.ENCODING_FILE)
        if codes.lower().endswith(".npz"):
            with open(codes, "rb") as f:  # byte-identical, as training workdirs keep it
                storage.write_bytes(dst, f.read())
        else:
            encoding_lib.save(enc, dst)
    storage.write_json(os.path.join(out, CONVERTED_FILE),
                       dict(provenance or {}, step=int(step),
                            codes=os.path.abspath(codes) if codes else None,
                            input_bgr=bool(cfg.input_bgr)))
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
    except config_lib.USER_ERRORS as e:
        return config_lib.cli_error(e, 1)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

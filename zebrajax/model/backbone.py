"""PyTorch weight files, and the ImageNet encoders (config ``backbone_weights``).

EfficientNet encoders (``net.encoder = "efficientnet_b4" | "efficientnet_lite0"``) take the stem and
stages 1-3 (weights and BatchNorm statistics; the official code's ``features[0:4]``) from an
ImageNet file in torchvision's layout (B4: ``efficientnet_b4_rwightman-7eb33cd5.pth``) or the
lukemelas layout (Lite0: ``efficientnet-lite0-57934424.pth``), and with ``net.tail = "imagenet"``
stages 4-7 too (:func:`effnet_arrays`); the 1x1 ``final_{n}``, the ASPP, the decoder and the head
keep their initialisation.

The ResNet-34 encoder:

The official code builds a torchvision ``resnet34``, loads ``resnet34-333f7ec4.pth`` into it and
keeps its first six children: ``conv1``, ``bn1``, ReLU, max-pool, ``layer1`` and ``layer2``.
:func:`load_backbone` does the same to a freshly initialised zebrajax network: the torchvision
tensors

    conv1.weight, bn1.*, layer1.{0..2}.*, layer2.{0..3}.*   (BN running stats included)

replace ``stem_conv``, ``stem_bn``, ``layer1_*`` and ``layer2_*``; everything else (the new
dilated ``layer4``/``layer5``, ASPP, decoder, head) keeps its random initialisation, and the
torchvision ``layer3``, ``layer4`` and ``fc`` are ignored, as in the official code.

Weight files are read by :func:`read_state_dict` (shared with :mod:`zebrajax.convert`):

- ``.pth`` / ``.pt`` / ``.ckpt`` / ``.tar`` / ``.bin``: ``torch.save`` files (the zip format and
  the legacy one), read by :func:`zebrajax.model.pth.load` without PyTorch: a restricted
  unpickler that builds only tensors and plain containers, so no code from the file runs
  (bfloat16 tensors become float32, exactly);
- ``.safetensors``: read with ``safetensors.numpy``;
- ``.npz``: read with ``np.load(allow_pickle=False)``.

None of them needs PyTorch.  TorchScript archives (``torch.jit.save``) are refused: save the
model's ``state_dict()`` with ``torch.save`` instead.

Note the input convention: the ImageNet statistics are RGB.  Training from these weights with
``input_bgr = False`` (the zebrajax default) feeds them the channel order they were trained
on; the official code fed BGR crops (OpenCV's order) normalised with those RGB statistics.
"""

from __future__ import annotations

import os
import re

import ml_dtypes
import numpy as np

from zebrajax.model import efficientnet, interop, pth, weights

TORCH_SUFFIXES = (".pth", ".pt", ".ckpt", ".tar", ".bin")
WRAPPER_KEYS = ("model_state_dict", "state_dict", "model")  # dicts that hold the state dict

# torchvision ResNet-34 prefix <-> official BinaryCodeNet prefix (the shared modules of
# ``net.resnet.resnet``: 0 = conv1, 1 = bn1, 4 = layer1, 5 = layer2).
TORCHVISION_TO_OFFICIAL = (
    ("conv1.", "net.resnet.resnet.0."),
    ("bn1.", "net.resnet.resnet.1."),
    ("layer1.", "net.resnet.resnet.4."),
    ("layer2.", "net.resnet.resnet.5."),
)
RESNET34_WIDTH = 64  # torchvision ResNet-34 stem / layer1 width (layer2: 128)
RESNET34_BLOCKS = (3, 4)  # layer1, layer2 blocks
_REPLACED = re.compile(r"stem_conv|stem_bn|layer1_\d+|layer2_\d+")


# --------------------------------------------------------------------------------------------
# Reading weight files.
# --------------------------------------------------------------------------------------------


def _state_array(value, path: str, key: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor "
                         "(expected a state dict, or a dict holding one as 'model_state_dict')")
    if value.dtype == ml_dtypes.bfloat16:  # float32 with the same bits in the top half (exact)
        return (value.view(np.uint16).astype(np.uint32) << 16).view(np.float32)
    return value


def _read_torch(path: str):
    obj = pth.load(path)  # PthError / UnsafePickleError (ValueErrors) name the file
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: holds a {type(obj).__name__}, not a state dict")
    meta = {}
    for wrapper in WRAPPER_KEYS:
        if wrapper in obj and isinstance(obj[wrapper], dict):
            # A training checkpoint: keep its scalar fields (iteration_step, best_score, ...).
            # (best_score is a numpy.float64 in the official trainer's files: a Python number)
            meta = {k: v.item() if isinstance(v, np.generic) else v for k, v in obj.items()
                    if isinstance(v, (int, float, str, bool, np.number, np.bool_))}
            meta["wrapper_key"] = wrapper
            meta["other_keys"] = sorted(k for k in obj if k != wrapper)
            obj = obj[wrapper]
            break
    return {str(k): _state_array(v, path, str(k)) for k, v in obj.items()}, meta


def _read_safetensors(path: str):
    try:
        from safetensors.numpy import load_file
    except ImportError:
        raise ImportError(f"{path}: reading .safetensors needs the safetensors package "
                          "(pip install 'zebrajax[safetensors]')") from None
    try:
        return dict(load_file(path)), {}
    except Exception as e:
        raise ValueError(f"{path}: not a readable .safetensors file ({type(e).__name__}: {e})"
                         ) from e


def _read_npz(path: str):
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}, {}
    except Exception as e:
        raise ValueError(f"{path}: not a readable .npz file of plain arrays "
                         f"({type(e).__name__}: {e})") from e


def read_state_dict(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """A PyTorch-style state dict from a ``.pth`` (and the other torch suffixes),
    ``.safetensors`` or ``.npz`` file.

    A dict holding the state dict under ``model_state_dict`` (the ZebraPose checkpoints: also
    ``optimizer_state_dict``, ``iteration_step``, ``best_score``), ``state_dict`` or ``model`` is
    unwrapped; a ``module.`` prefix on every key (``nn.DataParallel``) is removed.

    Returns:
      (state_dict, meta): {key: np.ndarray in the PyTorch layout}, and the scalar fields of a
      wrapping checkpoint dict (``iteration_step``, ``best_score``, ...; empty for a bare dict).
    Raises:
      FileNotFoundError, ImportError (safetensors missing for a .safetensors file), or
      ValueError naming the file (and the key) when it is not a state dict (for a ``.pth``:
      :class:`zebrajax.model.pth.PthError`, or ``UnsafePickleError`` when its pickle names
      anything but tensors and plain containers).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: weight file not found")
    lower = path.lower()
    if lower.endswith(".safetensors"):
        sd, meta = _read_safetensors(path)
    elif lower.endswith(".npz"):
        sd, meta = _read_npz(path)
    elif lower.endswith(TORCH_SUFFIXES):
        sd, meta = _read_torch(path)
    else:
        raise ValueError(f"{path}: unknown weight-file type; expected one of "
                         f"{', '.join(TORCH_SUFFIXES)}, .safetensors or .npz")
    if not sd:
        raise ValueError(f"{path}: holds no tensors")
    if all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd, meta


# --------------------------------------------------------------------------------------------
# The ImageNet backbone.
# --------------------------------------------------------------------------------------------



def torchvision_name(collection: str, path: tuple[str, ...]) -> str | None:
    """The torchvision ResNet key of a zebrajax variable, or None for the layers that are not
    taken from torchvision (everything after ``layer2``)."""
    if not _REPLACED.fullmatch(path[0]):
        return None
    official = interop.official_name(collection, path)
    for tv, off in TORCHVISION_TO_OFFICIAL:
        if official.startswith(off):
            return tv + official[len(off):]
    raise AssertionError(f"{official}: not under a torchvision prefix")  # unreachable


def check_net(net_cfg) -> None:
    """ImageNet ResNet-34 weights fit only the full-width stem, layer1 and layer2 (EfficientNet
    encoders have fixed widths: any config fits)."""
    if net_cfg.encoder != "resnet34":
        return
    width, blocks = int(net_cfg.base_width), tuple(int(b) for b in net_cfg.blocks)
    if width != RESNET34_WIDTH:
        raise ValueError(f"backbone_weights needs net.base_width = {RESNET34_WIDTH} (the "
                         f"ResNet-34 widths), got {width}")
    if blocks[:2] != RESNET34_BLOCKS:
        raise ValueError(f"backbone_weights needs net.blocks to start with {RESNET34_BLOCKS} "
                         f"(ResNet-34 layer1 and layer2), got {blocks}")


def _gather(state_dict: dict, template, name_of) -> tuple[dict, list[str]]:
    """({(collection, *path): array in the Flax layout}, errors) for the variables of
    ``template`` that ``name_of(collection, path)`` names in ``state_dict`` (None: not taken)."""
    out, errors = {}, []
    for collection in ("params", "batch_stats"):
        for var_path, value in interop.flatten(dict(template.get(collection, {}))):
            key = name_of(collection, var_path)
            if key is None:
                continue
            if key not in state_dict:
                errors.append(f"missing {key}")
                continue
            arr = interop.to_flax_layout(var_path, state_dict[key])
            if arr.shape != tuple(value.shape):
                errors.append(f"{key} has shape {tuple(np.shape(state_dict[key]))}, the network "
                              f"needs {tuple(value.shape)} (Flax layout) for {'/'.join(var_path)}")
                continue
            out[(collection,) + var_path] = arr.astype(value.dtype)
    return out, errors


def backbone_arrays(state_dict: dict, template, path: str = "<state dict>") -> dict:
    """{(collection, *path): array in the Flax layout} for every stem/layer1/layer2 variable of
    ``template`` (a {"params", "batch_stats"} tree of arrays or ShapeDtypeStructs), taken from a
    torchvision-named ``state_dict``.  Raises ValueError naming ``path`` and every missing or
    mis-shaped key."""
    out, errors = _gather(state_dict, template, torchvision_name)
    _raise_if(errors, f"{path}: not torchvision ResNet-34 weights")
    return out


def _raise_if(errors: list[str], what: str) -> None:
    """A ValueError ``what: error; error; ...`` (the first 10) when there are errors."""
    if errors:
        shown = errors[:10] + ([f"... {len(errors) - 10} more"] if len(errors) > 10 else [])
        raise ValueError(f"{what}: " + "; ".join(shown))


def replace(variables, arrays: dict):
    """``variables`` with the leaves named in ``arrays`` ({(collection, *path): array})
    replaced; works on traced values (inside ``jit``), where the arrays become constants."""
    import jax.numpy as jnp

    def rebuild(tree, prefix):
        return {k: rebuild(v, prefix + (k,)) if hasattr(v, "items")
                else (jnp.asarray(arrays[prefix + (k,)]) if prefix + (k,) in arrays else v)
                for k, v in tree.items()}

    return {c: rebuild(dict(t), (c,)) if c in ("params", "batch_stats") else t
            for c, t in variables.items()}


def _effnet_layout(state_dict: dict, path: str) -> str:
    if "features.0.0.weight" in state_dict:
        return "torchvision"
    if "_conv_stem.weight" in state_dict:
        return "lukemelas"
    raise ValueError(f"{path}: not ImageNet EfficientNet weights (neither torchvision's "
                     "features.0.0.weight nor the lukemelas _conv_stem.weight)")


def effnet_arrays(state_dict: dict, template, encoder: str, tail: str,
                  path: str = "<state dict>") -> dict:
    """{(collection, *path): array in the Flax layout} of the ImageNet part of an EfficientNet
    encoder (``features_*``, and ``final_{i}_{b}`` when ``tail = "imagenet"``), from a torchvision-
    or lukemelas-named ``state_dict``.  Raises ValueError naming ``path`` and every missing or
    mis-shaped key."""
    layout = _effnet_layout(state_dict, path)
    layers = [s.layers for s in efficientnet.family(encoder).scaled_stages()]

    def name_of(collection, var_path):
        if is_pretrained(var_path[0], encoder, tail):
            return interop.imagenet_effnet_name(var_path, layout, layers)
        return None

    out, errors = _gather(state_dict, template, name_of)
    _raise_if(errors, f"{path}: not {encoder} ImageNet weights ({layout} layout)")
    return out


def is_pretrained(top: str, encoder: str, tail: str) -> bool:
    """Whether the top-level module ``top`` of the network is one that ``backbone_weights``
    loads: ResNet-34's stem, layer1 and layer2; EfficientNet's ``features_*`` (and the
    ``final_{i}_{b}`` tail stages with ``net.tail = "imagenet"``)."""
    if encoder == "resnet34":
        return bool(_REPLACED.fullmatch(top))
    return top.startswith("features_") or (tail == "imagenet"
                                           and re.fullmatch(r"final_\d+_\d+", top) is not None)


def load_backbone(variables, path: str | os.PathLike, net_cfg):
    """Initialised zebrajax variables with the stem, layer1 and layer2 (weights and BatchNorm
    statistics) taken from torchvision ResNet-34 ImageNet weights in ``path``.

    Args:
      variables: {"params", "batch_stats"} of :class:`zebrajax.model.network.ZebraPoseNet`.
      path: a torchvision ``resnet34`` / ``efficientnet_b4`` or lukemelas EfficientNet-Lite0
        state dict (``.pth``, ``.safetensors`` or ``.npz``; see
        :func:`read_state_dict`), ``"torchvision"`` (the official file, downloaded once and
        checked) or ``"package"`` (Lite0: the installed package's file); see
        :func:`zebrajax.model.weights.resolve`.
      net_cfg: the network config (``net`` of the training config or a ``NetConfig``): the
        encoder and tail; ResNet-34 needs ``base_width = 64`` and ``blocks[:2] = (3, 4)``.
    """
    check_net(net_cfg)
    encoder = net_cfg.encoder
    path = weights.resolve(os.fspath(path), encoder=encoder)
    sd, _ = read_state_dict(path)
    if encoder == "resnet34":
        return replace(variables, backbone_arrays(sd, variables, os.fspath(path)))
    return replace(variables, effnet_arrays(sd, variables, encoder, net_cfg.tail,
                                            os.fspath(path)))

"""Official ZebraPose ``BinaryCodeNet`` state dicts -> zebrajax variables, checked key by key.

The network size (width, blocks, code length, radix-ablation head) is read from the tensor
shapes (:func:`infer_net_config`); every key and shape is then checked against that zebrajax
network, the aliases (``resnet_layer_{1,2,3}``) must equal the tensors they alias, and the errors
name the file and the key.  The names and layouts are mapped by :mod:`zebrajax.model.interop`.
"""

from __future__ import annotations

import math
import re

import numpy as np

from zebrajax import config
from zebrajax.model import interop, network

_HEAD = "net.aspp.conv_1x1_4.weight"  # binary net: 1 mask + bits code channels
_HEAD_CODE = "net.aspp.conv_1x1_4_code.weight"  # radix ablation: n_digits * radix channels
_STEM = "net.resnet.resnet.0.weight"
_STAGES = ("net.resnet.resnet.4.", "net.resnet.resnet.5.", "net.resnet.layer4.",
           "net.resnet.layer5.")  # layer1, layer2, layer4, layer5
_ABLATION_BITS = 16  # the official radix ablations all code 16 bits (r^d = 65536)
_EFFNET_STEM = "net.efficientnet.efficientnet.0.0.weight"  # the BOP'22 EfficientNet-B4 network
# The official efficientnet_upsampled keeps all of torchvision's B4 ``features`` but runs only
# features[0:4]; features[4:9] are in its state dict and never used: dropped on conversion.
UNUSED = re.compile(r"net\.efficientnet\.efficientnet\.[4-8]\.")


# --------------------------------------------------------------------------------------------
# State dict -> zebrajax variables.
# --------------------------------------------------------------------------------------------


def _canonical_shapes(state_dict: dict) -> dict[str, tuple[int, ...]]:
    out = {}
    for k, v in state_dict.items():
        out.setdefault(interop.canonical(k), tuple(np.shape(v)))
    return out


def infer_net_config(state_dict: dict, path: str = "<state dict>") -> network.NetConfig:
    """The :class:`zebrajax.network.NetConfig` whose tensors the official ``state_dict`` holds:
    the base width from the stem, the block counts from the stage indices, and the code length
    and radix from the head (``conv_1x1_4``: 1 + bits channels; the radix ablation's
    ``conv_1x1_4_code``: (16 / log2 r) * r channels).  Raises ValueError naming ``path``."""
    shapes = _canonical_shapes(state_dict)
    if _EFFNET_STEM in shapes:
        bits, radix = _head(shapes, path)
        if shapes[_EFFNET_STEM] != (48, 3, 3, 3):
            raise ValueError(f"{path}: {_EFFNET_STEM} has shape {shapes[_EFFNET_STEM]}; the "
                             "official EfficientNet network is B4 (48, 3, 3, 3)")
        return network.NetConfig(**{**config.base().net, "bits": int(bits), "radix": int(radix),
                                    "encoder": "efficientnet_b4", "tail": "new",
                                    "tail_stages": 4})
    if _STEM not in shapes:
        hint = ""
        if "conv1.weight" in state_dict:
            hint = " (it looks like a torchvision ResNet: use it as config backbone_weights)"
        elif "features.0.0.weight" in state_dict or "_conv_stem.weight" in state_dict:
            hint = (" (it looks like an ImageNet EfficientNet: use it as config "
                    "backbone_weights with net.encoder set)")
        raise ValueError(f"{path}: no {_STEM} (nor its alias net.resnet.resnet_layer_1.0.weight)"
                         f" nor {_EFFNET_STEM}: not a ZebraPose BinaryCodeNet state dict{hint}")
    width = shapes[_STEM][0]
    blocks = []
    for prefix in _STAGES:
        ids = {int(m.group(1)) for k in shapes
               if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))}
        if not ids:
            raise ValueError(f"{path}: no {prefix}* tensors: not a ZebraPose BinaryCodeNet")
        blocks.append(max(ids) + 1)
    bits, radix = _head(shapes, path)
    try:  # the official network's decoder width and ASPP rates are config.base()'s
        return network.NetConfig(**{**config.base().net, "bits": int(bits), "radix": int(radix),
                                    "base_width": int(width), "blocks": tuple(blocks)})
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def _head(shapes: dict, path: str) -> tuple[int, int]:
    """(bits, radix) from the head: ``conv_1x1_4`` (1 + bits channels) or the radix ablation's
    ``conv_1x1_4_code`` ((16 / log2 r) * r channels)."""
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
    return bits, radix



def template_variables(net_cfg: network.NetConfig, input_size: int = 256):
    """Shapes (ShapeDtypeStructs) of the {"params", "batch_stats"} of the network."""
    return network.abstract_variables(network.ZebraPoseNet(net_cfg), input_size)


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

    Aliases (``net.resnet.resnet_layer_{1,2,3}.*``, the same modules as ``net.resnet.resnet.*``;
    ``net.efficientnet.eff_layer_{2,3,4}.*``) are optional but, when present, must equal their
    canonical tensor; the EfficientNet network's never-run ``features[4:9]`` (:data:`UNUSED`)
    are skipped.  Raises ValueError naming ``path`` and the keys that are unknown, missing,
    mis-shaped or inconsistent."""
    bn_modules = {k[: -len(".running_mean")] for k in expected if k.endswith(".running_mean")}
    out, errors, unknown = {}, [], []
    for key, value in state_dict.items():
        canon = interop.canonical(key)
        if UNUSED.match(canon):
            continue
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
                              net_cfg: network.NetConfig | None = None):
    """(variables, net_cfg): Flax {"params", "batch_stats"} (NumPy arrays) of the official
    ``state_dict`` (keys as in ``official_state_dict.tsv``; aliases and ``num_batches_tracked``
    allowed), for ``net_cfg`` (default: :func:`infer_net_config`)."""
    net_cfg = net_cfg or infer_net_config(state_dict, path)
    template = template_variables(net_cfg)
    checked = check_state_dict(state_dict, expected_shapes(template), path)
    zeros = {c: interop.unflatten({p: np.zeros(v.shape, v.dtype)
                                   for p, v in interop.flatten(dict(t))})
             for c, t in template.items()}  # from_official wants arrays (for the dtypes)
    return interop.from_official(checked, zeros), net_cfg

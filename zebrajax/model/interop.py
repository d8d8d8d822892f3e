"""Tensor names shared with the official PyTorch ``BinaryCodeNet_Deeplab`` (pure NumPy).

Every Flax variable of :class:`zebrajax.model.network.ZebraPoseNet` corresponds to one tensor of the
official state dict (``../shared/reference/official_state_dict.tsv``):

- conv kernels: Flax (kh, kw, in, out) <-> PyTorch (out, in, kh, kw), i.e.
  ``transpose(3, 2, 0, 1)``;
- transposed-conv kernels: Flax (kh, kw, out, in) with ``transpose_kernel=True`` <-> PyTorch
  ``ConvTranspose2d`` (in, out, kh, kw): the same permutation;
- BatchNorm: scale/bias <-> weight/bias, batch_stats mean/var <-> running_mean/running_var.

The official EfficientNet-B4 network (BOP'22, ``official_state_dict_effnet_b4.tsv``) maps the same
way: ``features_0`` / ``features_{s}_{b}`` <-> ``net.efficientnet.efficientnet.{s}.{b}.block.{i}``
(torchvision's ``features``), ``final_{i}_{b}`` / ``final_{n}`` <->
``net.efficientnet.final_layer``; the decoder and head keep the ResNet network's names.
:func:`imagenet_effnet_name` gives the torchvision / lukemelas key of the ImageNet weights of the
same modules.

The official dict also holds aliases (``net.resnet.resnet_layer_{1,2,3}.*`` share the modules of
``net.resnet.resnet.{0,1,4,5}.*``) and ``num_batches_tracked`` counters; :func:`from_official`
accepts either name and ignores the counters.
"""

from __future__ import annotations

import re

import numpy as np

_BN = {"scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"}
_UP = {"deconv": "0", "bn0": "1", "conv1": "3", "bn1": "4", "conv2": "6", "bn2": "7"}
_BLOCK = {"conv1": "conv1", "bn1": "bn1", "conv2": "conv2", "bn2": "bn2",
          "downsample_conv": "downsample.0", "downsample_bn": "downsample.1"}

# Official aliases -> canonical prefixes.
ALIASES = (
    ("net.resnet.resnet_layer_1.0.", "net.resnet.resnet.0."),
    ("net.resnet.resnet_layer_1.1.", "net.resnet.resnet.1."),
    ("net.resnet.resnet_layer_2.1.", "net.resnet.resnet.4."),
    ("net.resnet.resnet_layer_3.0.", "net.resnet.resnet.5."),
    ("net.efficientnet.eff_layer_2.0.", "net.efficientnet.efficientnet.0."),
    ("net.efficientnet.eff_layer_2.1.", "net.efficientnet.efficientnet.1."),
    ("net.efficientnet.eff_layer_3.0.", "net.efficientnet.efficientnet.2."),
    ("net.efficientnet.eff_layer_4.0.", "net.efficientnet.efficientnet.3."),
)

# MBConv roles -> (index in torchvision's ``block`` Sequential with an expansion conv, sub-key).
# Without expansion (expand ratio 1: stage 1 of the B0 table only) every index is one lower.
_MB_TORCHVISION = {"expand_conv": (0, "0"), "expand_bn": (0, "1"), "dw_conv": (1, "0"),
                   "dw_bn": (1, "1"), "se_reduce": (2, "fc1"), "se_expand": (2, "fc2"),
                   "project_conv": (3, "0"), "project_bn": (3, "1")}
# MBConv roles -> the lukemelas / TF-port names (EfficientNet-Lite files).
_MB_LUKEMELAS = {"expand_conv": "_expand_conv", "expand_bn": "_bn0",
                 "dw_conv": "_depthwise_conv", "dw_bn": "_bn1", "se_reduce": "_se_reduce",
                 "se_expand": "_se_expand", "project_conv": "_project_conv",
                 "project_bn": "_bn2"}
_CONV_BN = {"conv": "0", "bn": "1"}


def _tv_block(role: str, stage: int, tail: bool = False) -> str:
    """torchvision key (below the block) of an MBConv submodule: block ``role`` of ``stage``
    (the trunk's stage 1 has no expansion; every tail stage has)."""
    idx, sub = _MB_TORCHVISION[role]
    has_expand = tail or stage != 1
    return f"block.{idx - (not has_expand)}.{sub}"


def _effnet_module_key(path: tuple[str, ...]) -> str | None:
    """Official key prefix of an EfficientNet-encoder module, or None for other modules."""
    top = path[0]
    if top == "features_0":
        return f"net.efficientnet.efficientnet.0.{_CONV_BN[path[1]]}"
    m = re.fullmatch(r"features_(\d+)_(\d+)", top)
    if m:
        return (f"net.efficientnet.efficientnet.{m.group(1)}.{m.group(2)}."
                f"{_tv_block(path[1], int(m.group(1)))}")
    m = re.fullmatch(r"final_(\d+)_(\d+)", top)
    if m:
        return (f"net.efficientnet.final_layer.{m.group(1)}.{m.group(2)}."
                f"{_tv_block(path[1], 0, tail=True)}")
    m = re.fullmatch(r"final_(\d+)", top)
    if m:
        return f"net.efficientnet.final_layer.{m.group(1)}.{_CONV_BN[path[1]]}"
    return None


def _module_key(path: tuple[str, ...]) -> str:
    """Official module prefix of a Flax module path (without the leaf)."""
    top = path[0]
    effnet = _effnet_module_key(path)
    if effnet is not None:
        return effnet
    if top == "stem_conv":
        return "net.resnet.resnet.0"
    if top == "stem_bn":
        return "net.resnet.resnet.1"
    m = re.fullmatch(r"layer([1245])_(\d+)", top)
    if m:
        stage, i = m.group(1), m.group(2)
        prefix = {"1": "net.resnet.resnet.4", "2": "net.resnet.resnet.5",
                  "4": "net.resnet.layer4", "5": "net.resnet.layer5"}[stage]
        return f"{prefix}.{i}.{_BLOCK[path[1]]}"
    if top == "aspp":
        return f"net.aspp.{path[1]}"
    if top in ("upsample_1", "upsample_2"):
        return f"net.aspp.{top}.{_UP[path[1]]}"
    if top.startswith("conv_1x1_4"):
        return f"net.aspp.{top}"
    raise KeyError(f"no official name for Flax module {'/'.join(path)}")


def _leaf(module: str, leaf: str) -> str:
    if leaf == "kernel":
        return f"{module}.weight"
    return f"{module}.{_BN[leaf]}"  # conv and BatchNorm biases are both ".bias"


def official_name(collection: str, path: tuple[str, ...]) -> str:
    """The official state-dict key of a Flax variable (collection "params" or "batch_stats")."""
    return _leaf(_module_key(path[:-1]), path[-1])


def imagenet_effnet_name(path: tuple[str, ...], layout: str, stage_layers=()) -> str | None:
    """The key of a Flax EfficientNet variable (classifier or ZebraPose encoder) in an ImageNet
    state dict, or None for a module such files do not hold (the encoder's 1x1 ``final_{n}``).

    ``layout = "torchvision"`` (``features.{s}.{b}.block...``, ``features.{n+1}`` the head,
    ``classifier.1`` the dense layer) or ``"lukemelas"`` (``_conv_stem``, ``_bn0``,
    ``_blocks.{k}._depthwise_conv``, ..., ``_conv_head``, ``_bn1``, ``_fc``; ``k`` counts blocks
    over the stages, so ``stage_layers`` (blocks per stage) is needed).  The encoder's tail
    ``final_{i}_{b}`` is stage ``4 + i`` of the table."""
    module, leaf = path[:-1], path[-1]
    top = module[0]
    m = re.fullmatch(r"(features|final)_(\d+)_(\d+)", top)
    stage = block = None
    if m:
        stage = int(m.group(2)) + (3 + 1 if m.group(1) == "final" else 0)
        block = int(m.group(3))
    elif re.fullmatch(r"final_\d+", top):
        return None
    if layout == "torchvision":
        if top == "features_0":
            return _leaf(f"features.0.{_CONV_BN[module[1]]}", leaf)
        if stage is not None:
            return _leaf(f"features.{stage}.{block}.{_tv_block(module[1], stage)}", leaf)
        if top == "head":
            return _leaf(f"features.{len(stage_layers) + 1}.{_CONV_BN[module[1]]}", leaf)
        if top == "fc":
            return _leaf("classifier.1", leaf)
    elif layout == "lukemelas":
        if top == "features_0":
            return _leaf({"conv": "_conv_stem", "bn": "_bn0"}[module[1]], leaf)
        if stage is not None:
            k = sum(stage_layers[: stage - 1]) + block
            return _leaf(f"_blocks.{k}.{_MB_LUKEMELAS[module[1]]}", leaf)
        if top == "head":
            return _leaf({"conv": "_conv_head", "bn": "_bn1"}[module[1]], leaf)
        if top == "fc":
            return _leaf("_fc", leaf)
    else:
        raise ValueError(f"unknown ImageNet layout {layout!r}")
    raise KeyError(f"no ImageNet name for Flax module {'/'.join(module)}")


def flatten(tree, prefix=()):
    """Yield (path tuple, leaf) of a nested mapping (dicts, FrozenDicts)."""
    for k, v in tree.items():
        if hasattr(v, "items"):
            yield from flatten(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _to_torch_layout(path, value):
    value = np.asarray(value)
    if path[-1] == "kernel":
        return np.transpose(value, (3, 2, 0, 1)) if value.ndim == 4 else value.T
    return value


def to_flax_layout(path, value):
    value = np.asarray(value)
    if path[-1] == "kernel":  # conv (O, I, kh, kw) -> (kh, kw, I, O); dense (O, I) -> (I, O)
        return np.transpose(value, (2, 3, 1, 0)) if value.ndim == 4 else value.T
    return value



def to_official(variables) -> dict[str, np.ndarray]:
    """Flax {"params", "batch_stats"} -> a dict keyed and laid out like the official state dict
    (canonical keys only, no ``num_batches_tracked``)."""
    out = {}
    for collection in ("params", "batch_stats"):
        for path, value in flatten(dict(variables.get(collection, {}))):
            key = official_name(collection, path)
            if key in out:
                raise ValueError(f"two Flax variables map to {key}")
            out[key] = _to_torch_layout(path, value)
    return out


def canonical(key: str) -> str:
    """Resolve an official alias key to its canonical name."""
    for alias, target in ALIASES:
        if key.startswith(alias):
            return target + key[len(alias):]
    return key


def from_official(state_dict: dict, template) -> dict:
    """Official state dict (numpy arrays; prefix ``module.`` tolerated) -> Flax variables shaped
    like ``template``.  Raises naming every missing or mis-shaped key."""
    sd = {}
    for k, v in state_dict.items():
        k = k[len("module."):] if k.startswith("module.") else k
        if k.endswith("num_batches_tracked"):
            continue
        sd.setdefault(canonical(k), np.asarray(v))
    errors, used, out = [], set(), {}
    for collection in ("params", "batch_stats"):
        flat = {}
        for path, value in flatten(dict(template.get(collection, {}))):
            key = official_name(collection, path)
            if key not in sd:
                errors.append(f"missing {key}")
                continue
            arr = to_flax_layout(path, sd[key])
            if arr.shape != tuple(np.shape(value)):
                errors.append(f"{key}: shape {sd[key].shape} does not fit {tuple(np.shape(value))}")
                continue
            used.add(key)
            flat[path] = arr.astype(np.asarray(value).dtype)
        out[collection] = unflatten(flat)
    unused = sorted(set(sd) - used)
    if unused:
        errors.append(f"unused keys: {unused[:8]}{' ...' if len(unused) > 8 else ''}")
    if errors:
        raise ValueError("state dict does not match the network: " + "; ".join(errors))
    return out


def unflatten(flat: dict) -> dict:
    """Inverse of :func:`flatten`: {path tuple: leaf} -> nested dicts."""
    out: dict = {}
    for path, v in flat.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = v
    return out


def read_reference_tsv(path) -> dict[str, tuple[int, ...]]:
    """The shape of every tensor in ``official_state_dict.tsv`` (total lines skipped)."""
    shapes = {}
    with open(path) as f:
        for line in f:
            parts = line.rstrip("\n").split("\t")
            if len(parts) < 2 or not parts[0].startswith("net."):
                continue
            shapes[parts[0]] = tuple(int(s) for s in parts[1].split(",")) if parts[1] else ()
    return shapes

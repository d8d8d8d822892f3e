"""The EfficientNet family in Flax linen: one block (MBConv), one stage table, width / depth
multipliers, and the two weight conventions zebrajax reads.

Families (:data:`FAMILIES`):

- ``efficientnet_b4``: torchvision's ``efficientnet_b4`` (the official ZebraPose BOP'22 encoder,
  ``efficientnet_b4_rwightman-7eb33cd5.pth``): SiLU, squeeze-excite (squeeze = in / 4), symmetric
  padding (k - 1) / 2, BatchNorm eps 1e-5 / momentum 0.1 (torchvision's default for b0-b4),
  width x1.4, depth x1.8;
- ``efficientnet_lite0``: EfficientNet-Lite0 as converted from the TF checkpoints in the lukemelas
  layout (``efficientnet-lite0-57934424.pth``): ReLU6, no squeeze-excite, TF "SAME" padding (for a
  stride 2: one row / column more below and right), BatchNorm eps 1e-3 / momentum 0.01.

Both use the EfficientNet-B0 stage table (:data:`B0_STAGES`: expand ratio, kernel, stride, in, out,
layers), scaled with :func:`make_divisible` (channels, divisor 8) and ceil (layers), and
stochastic depth ("drop connect") 0.2 x block index / blocks on residual blocks in training.

Flax module names are role-based (``features_0`` the stem, ``features_{s}_{b}`` block b of stage s,
inside a block ``expand_conv/expand_bn``, ``dw_conv/dw_bn``, ``se_reduce/se_expand``,
``project_conv/project_bn``; ``head`` and ``fc`` for the classifier); :mod:`zebrajax.model.interop`
maps them to torchvision's and the lukemelas keys.

:class:`EfficientNet` is the ImageNet classifier (used to check imported weights by their logits);
:func:`encoder` is the ZebraPose encoder built from the same modules (see its docstring).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from zebrajax.model import cpu_conv


@dataclasses.dataclass(frozen=True)
class Stage:
    """One row of the EfficientNet stage table (the B0 values; scaled by the family)."""

    expand: int
    kernel: int
    stride: int
    cin: int
    cout: int
    layers: int


# EfficientNet-B0 (Tan & Le 2019, Table 1; torchvision ``_efficientnet_conf``).
B0_STAGES = (
    Stage(1, 3, 1, 32, 16, 1),
    Stage(6, 3, 2, 16, 24, 2),
    Stage(6, 5, 2, 24, 40, 2),
    Stage(6, 3, 2, 40, 80, 3),
    Stage(6, 5, 1, 80, 112, 3),
    Stage(6, 5, 2, 112, 192, 4),
    Stage(6, 3, 1, 192, 320, 1),
)


def make_divisible(v: float, divisor: int = 8) -> int:
    """Round channels to a multiple of ``divisor``, never more than 10 % down (the TF / torchvision
    rule)."""
    new = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new < 0.9 * v:
        new += divisor
    return int(new)


@dataclasses.dataclass(frozen=True)
class Family:
    """An EfficientNet variant: multipliers and the block's conventions."""

    name: str
    width_mult: float
    depth_mult: float
    act: str  # "silu" or "relu6"
    se: bool  # squeeze-excite in every block
    padding: str  # "symmetric" (torchvision) or "same" (TF)
    bn_eps: float
    bn_momentum: float  # PyTorch convention (0.1 = Flax 0.9)
    fix_stem_head: bool  # Lite: stem 32 and head 1280 whatever the width multiplier
    round_mid: bool  # expanded width rounded to a multiple of 8 (torchvision) or in x expand
    stem: int = 32
    head: int = 1280  # classifier head width at width 1.0 (torchvision b*: 4 x last stage)
    drop_connect: float = 0.2
    stages: tuple[Stage, ...] = B0_STAGES

    def channels(self, c: int) -> int:
        return make_divisible(c * self.width_mult)

    def scaled_stages(self) -> tuple[Stage, ...]:
        return tuple(dataclasses.replace(
            s, cin=self.channels(s.cin), cout=self.channels(s.cout),
            layers=int(math.ceil(s.layers * self.depth_mult))) for s in self.stages)

    @property
    def stem_width(self) -> int:
        return self.stem if self.fix_stem_head else self.channels(self.stem)

    @property
    def head_width(self) -> int:
        if self.fix_stem_head:
            return self.head
        return 4 * self.scaled_stages()[-1].cout


FAMILIES = {
    "efficientnet_b4": Family("efficientnet_b4", 1.4, 1.8, act="silu", se=True,
                              padding="symmetric", bn_eps=1e-5, bn_momentum=0.1,
                              fix_stem_head=False, round_mid=True),
    "efficientnet_lite0": Family("efficientnet_lite0", 1.0, 1.0, act="relu6", se=False,
                                 padding="same", bn_eps=1e-3, bn_momentum=0.01,
                                 fix_stem_head=True, round_mid=False),
}


def family(name: str) -> Family:
    if name not in FAMILIES:
        raise ValueError(f"unknown EfficientNet {name!r}; known: {sorted(FAMILIES)}")
    return FAMILIES[name]


def activation(name: str):
    if name == "silu":
        return nn.silu
    if name == "relu6":
        return lambda x: jnp.clip(x, 0.0, 6.0)
    raise ValueError(f"unknown activation {name!r}")


def conv_padding(padding: str, in_hw: Sequence[int], k: int, stride: int, dilation: int):
    """Explicit (lo, hi) pads per axis: torchvision's symmetric (k - 1) / 2 x dilation, or TF
    "SAME" (the output is ceil(in / stride); an odd total pad puts the extra row below)."""
    if padding == "symmetric":
        p = (k - 1) // 2 * dilation
        return [(p, p)] * 2
    if padding == "same":
        pads = []
        for n in in_hw:
            out = -(-n // stride)
            total = max((out - 1) * stride + (k - 1) * dilation + 1 - n, 0)
            pads.append((total // 2, total - total // 2))
        return pads
    raise ValueError(f"unknown padding {padding!r}")


# He (fan-out, normal) like torchvision's EfficientNet init; PyTorch's default for new layers.
trunk_kernel_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
torch_default_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _bias_init(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound,
                                                                    bound)


class DepthwiseConv(nn.Module):
    """A depthwise k x k convolution, kernel (k, k, 1, C) (the layout of ``nn.Conv`` with
    ``feature_group_count = C``; the same parameters).

    ``impl`` is the resolved ``net.conv_impl``: ``"xla"``, ``lax.conv_general_dilated`` with C
    groups; ``"cpu"``, :func:`zebrajax.model.cpu_conv.depthwise_conv`: the sum
    over the k*k kernel taps of a strided slice of the padded input times that tap's C weights,
    with a per-sample kernel gradient; the same values in another order, 3-50x faster than
    XLA:CPU's grouped convolutions and their gradients (``benchmarks/bench_vs_torch.py
    --layers``)."""

    features: int
    kernel: int
    stride: int = 1
    dilation: int = 1
    padding: Sequence[tuple[int, int]] = ((0, 0), (0, 0))
    impl: str = "xla"
    kernel_init: nn.initializers.Initializer = trunk_kernel_init
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        k, s, d = self.kernel, self.stride, self.dilation
        w = self.param("kernel", self.kernel_init, (k, k, 1, self.features), jnp.float32)
        x = x.astype(self.dtype)
        w = w.astype(self.dtype)
        if self.impl == "xla":
            return jax.lax.conv_general_dilated(
                x, w, (s, s), tuple(self.padding), rhs_dilation=(d, d),
                dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=self.features)
        padding = tuple(tuple(int(v) for v in p) for p in self.padding)
        return cpu_conv.depthwise_conv(x, w, k, s, d, padding)


@dataclasses.dataclass(frozen=True)
class BlockSpec:
    """One MBConv block, fully resolved."""

    cin: int
    cout: int
    expand: int
    kernel: int
    stride: int
    dilation: int
    drop_rate: float  # stochastic depth probability (training only)


def _conv_cls(impl: str):
    return cpu_conv.Conv if impl == "cpu" else nn.Conv


class MBConv(nn.Module):
    """Inverted residual block: [1x1 expand-BN-act] -> depthwise kxk-BN-act -> [squeeze-excite]
    -> 1x1 project-BN, plus the input (with stochastic depth in training) when the shapes agree."""

    spec: BlockSpec
    fam: Family
    bn_eps: float
    bn_momentum: float  # PyTorch convention
    conv_impl: str = "xla"
    kernel_init: nn.initializers.Initializer = trunk_kernel_init
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool):
        b, fam = self.spec, self.fam
        act = activation(fam.act)
        Conv = _conv_cls(self.conv_impl)
        bn = lambda name: nn.BatchNorm(  # noqa: E731
            use_running_average=not train, momentum=1.0 - self.bn_momentum,
            epsilon=self.bn_eps, dtype=self.dtype, name=name)
        conv1x1 = lambda f, name: Conv(  # noqa: E731
            f, (1, 1), use_bias=False, kernel_init=self.kernel_init, dtype=self.dtype, name=name)
        inp = x
        mid = make_divisible(b.cin * b.expand) if fam.round_mid else b.cin * b.expand
        if b.expand != 1:
            x = act(bn("expand_bn")(conv1x1(mid, "expand_conv")(x)))
        pads = conv_padding(fam.padding, x.shape[1:3], b.kernel, b.stride, b.dilation)
        x = DepthwiseConv(mid, b.kernel, b.stride, b.dilation, tuple(pads), impl=self.conv_impl,
                          kernel_init=self.kernel_init, dtype=self.dtype, name="dw_conv")(x)
        x = act(bn("dw_bn")(x))
        if fam.se:
            squeeze = max(1, b.cin // 4)
            s = jnp.mean(x, axis=(1, 2), keepdims=True)
            s = nn.Conv(squeeze, (1, 1), kernel_init=self.kernel_init, bias_init=_bias_init(mid),
                        dtype=self.dtype, name="se_reduce")(s)
            s = nn.Conv(mid, (1, 1), kernel_init=self.kernel_init,
                        bias_init=_bias_init(squeeze), dtype=self.dtype,
                        name="se_expand")(act(s))
            x = x * jax.nn.sigmoid(s)
        x = bn("project_bn")(conv1x1(b.cout, "project_conv")(x))
        if b.stride == 1 and b.cin == b.cout:
            if train and b.drop_rate > 0.0:
                keep = 1.0 - b.drop_rate
                mask = jax.random.bernoulli(self.make_rng("dropout"), keep, (x.shape[0], 1, 1, 1))
                x = x * mask.astype(x.dtype) / keep
            x = x + inp
        return x


def stem(x, fam: Family, train: bool, conv_impl: str, dtype, name: str = "features_0"):
    """Stem: 3x3 / 2 conv - BN - act (called inside a parent's compact method)."""
    return ConvBNAct(fam.stem_width, 3, 2, fam, fam.bn_eps, fam.bn_momentum, conv_impl,
                     dtype=dtype, name=name)(x, train)


class ConvBNAct(nn.Module):
    """conv (no bias) - BN - activation: the stem and the 1x1 heads (``conv``, ``bn``)."""

    features: int
    kernel: int
    stride: int
    fam: Family
    bn_eps: float
    bn_momentum: float
    conv_impl: str = "xla"
    kernel_init: nn.initializers.Initializer = trunk_kernel_init
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool):
        pads = conv_padding(self.fam.padding, x.shape[1:3], self.kernel, self.stride, 1)
        x = _conv_cls(self.conv_impl)(self.features, (self.kernel, self.kernel),
                                      (self.stride, self.stride), padding=pads, use_bias=False,
                                      kernel_init=self.kernel_init, dtype=self.dtype,
                                      name="conv")(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=1.0 - self.bn_momentum,
                         epsilon=self.bn_eps, dtype=self.dtype, name="bn")(x)
        return activation(self.fam.act)(x)


def block_specs(fam: Family, stages: Sequence[Stage], first_id: int = 0,
                total: int | None = None, dilations: Sequence[int] | None = None,
                strides: Sequence[int] | None = None) -> list[list[BlockSpec]]:
    """The blocks of ``stages`` (already scaled): the first block of a stage takes its stride and
    input width, the others stride 1 and the output width; block i of ``total`` gets
    stochastic depth ``drop_connect x i / total`` (torchvision's and lukemelas' rule)."""
    total = total if total is not None else sum(s.layers for s in stages)
    out, i = [], first_id
    for si, s in enumerate(stages):
        stride = s.stride if strides is None else strides[si]
        dil = 1 if dilations is None else dilations[si]
        blocks = []
        for b in range(s.layers):
            blocks.append(BlockSpec(s.cin if b == 0 else s.cout, s.cout, s.expand, s.kernel,
                                    stride if b == 0 else 1, dil,
                                    fam.drop_connect * float(i) / total))
            i += 1
        out.append(blocks)
    return out


class EfficientNet(nn.Module):
    """The ImageNet classifier of a family: stem, the 7 stages, 1x1 head, global average pool,
    dense 1000 (dropout omitted: inference only).  ``__call__(x)`` -> logits (B, 1000)."""

    fam: Family
    num_classes: int = 1000
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, x, train: bool = False):
        fam = self.fam
        x = stem(x, fam, train, self.conv_impl, jnp.float32)
        for s, blocks in enumerate(block_specs(fam, fam.scaled_stages()), start=1):
            for b, spec in enumerate(blocks):
                x = MBConv(spec, fam, fam.bn_eps, fam.bn_momentum, self.conv_impl,
                           name=f"features_{s}_{b}")(x, train)
        x = ConvBNAct(fam.head_width, 1, 1, fam, fam.bn_eps, fam.bn_momentum, self.conv_impl,
                      name="head")(x, train)
        x = jnp.mean(x, axis=(1, 2))
        return nn.Dense(self.num_classes, name="fc")(x)


# --------------------------------------------------------------------------------------------
# The ZebraPose encoder.
# --------------------------------------------------------------------------------------------

TRUNK_STAGES = 3  # stages 1-3 keep their strides: the trunk ends at output stride 8
TAIL_BN = (1e-3, 0.01)  # the official final_layer's BatchNorm (eps, PyTorch momentum)
TAILS = ("new", "imagenet")
TAIL_STAGES = len(B0_STAGES) - TRUNK_STAGES  # the most stages the tail can keep (4)


def tail_dilations(stages: Sequence[Stage]) -> list[int]:
    """Dilation of each tail stage when its strides are removed (DeepLab): the product of the
    strides before it, so the ImageNet filters keep their receptive field."""
    out, d = [], 1
    for s in stages:
        d *= s.stride
        out.append(d)
    return out


def encoder(x, fam: Family, train: bool, *, tail: str, conv_impl: str, dtype,
            tail_stages: int = 4):
    """The ZebraPose EfficientNet encoder, called inside the parent network's compact method
    (the modules are the parent's): -> (x_high at stride 8, x_64 at stride 4, x_128 at stride 2).

    - trunk: the stem and stages 1-3 at their own strides (the ImageNet part: torchvision's
      ``features[0:4]`` for B4); x_128 = after stage 1, x_64 = after stage 2;
    - tail: stages 4-7 of the table at stride 1 (``final_{i}_{b}``), or only the first
      ``tail_stages`` of them (the later ones, the widest, cost most of a CPU step), then a 1x1
      conv-BN-act to the same width (``final_{n}``).  ``tail = "new"`` is the official
      ``efficientnet_upsampled``: new weights, no dilation, BatchNorm eps 1e-3 / momentum 0.01,
      stochastic depth 0.2 x i / n over the tail's own blocks.  ``tail = "imagenet"``: the same
      shapes, dilated by the strides removed (so ImageNet weights of those stages fit and keep
      their receptive field), with the family's BatchNorm.
    """
    stages = fam.scaled_stages()  # (tail and tail_stages are checked by NetConfig)
    trunk = stages[:TRUNK_STAGES]
    rest = stages[TRUNK_STAGES:TRUNK_STAGES + tail_stages]
    total = sum(s.layers for s in stages)
    x = stem(x, fam, train, conv_impl, dtype)
    skips = []
    for s, blocks in enumerate(block_specs(fam, trunk, total=total), start=1):
        for b, spec in enumerate(blocks):
            x = MBConv(spec, fam, fam.bn_eps, fam.bn_momentum, conv_impl, dtype=dtype,
                       name=f"features_{s}_{b}")(x, train)
        skips.append(x)
    if tail == "new":
        specs = block_specs(fam, rest, strides=[1] * len(rest))
        eps, mom, init = TAIL_BN[0], TAIL_BN[1], torch_default_kernel_init
    else:
        first = sum(s.layers for s in trunk)
        specs = block_specs(fam, rest, first_id=first, total=total, strides=[1] * len(rest),
                            dilations=tail_dilations(rest))
        eps, mom, init = fam.bn_eps, fam.bn_momentum, trunk_kernel_init
    for i, blocks in enumerate(specs):
        for b, spec in enumerate(blocks):
            x = MBConv(spec, fam, eps, mom, conv_impl, kernel_init=init, dtype=dtype,
                       name=f"final_{i}_{b}")(x, train)
    width = rest[-1].cout
    x = ConvBNAct(width, 1, 1, fam, eps, mom, conv_impl, kernel_init=init, dtype=dtype,
                  name=f"final_{len(rest)}")(x, train)
    return x, skips[1], skips[0]

"""The ZebraPose network in Flax linen: an encoder (OS 8) + ASPP + a two-step skip decoder.

The encoder is ``net.encoder``: the paper's ResNet-34 (below), or an EfficientNet
(:mod:`zebrajax.model.efficientnet`: the official BOP'22 B4 network, or Lite0), which returns the
same three maps (stride 8, and the skips at strides 4 and 2) to the same ASPP and decoder.

Input (B, S, S, 3) float32 (normalised RGB; S = 256 in the paper) -> logits at (S/2, S/2):
``mask`` (B, S/2, S/2) and ``codes`` (B, S/2, S/2, n_digits) for radix 2, or
(B, S/2, S/2, n_digits, radix) for radix > 2 (digit-major channels, as the official
``conv_1x1_4_code``).  Digit / bit 0 is the MSB, the coarsest split.

The layer structure follows the official ``BinaryCodeNet_Deeplab`` exactly: torchvision ResNet-34
stem, layer1, layer2; two new dilated stages (``layer4``: 6 blocks, dilation 2; ``layer5``: 3
blocks, dilation 4; output stride 8); ASPP with four conv branches
(1x1, 3x3 at dilations 6, 12, 18) and an image-pooling branch, fused by a 1x1 conv; decoder
``upsample_1`` (ConvTranspose 3x3/2 + 2 convs) -> concat x_64 -> ``upsample_2`` -> concat x_128
-> 1x1 head.  Module names mirror the official state-dict keys (see ``zebrajax.model.interop``), so
published weights map one to one.  ``base_width`` and ``blocks`` shrink it for CPU configs.

BatchNorm: PyTorch's momentum 0.1 is Flax's ``momentum=0.9``; eps 1e-5.  New convs are initialised
like PyTorch's defaults (kaiming-uniform, a = sqrt(5): U(+-1/sqrt(fan_in)), biases likewise).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from zebrajax import config
from zebrajax.model import cpu_conv, efficientnet

# PyTorch's default conv init: kaiming_uniform(a=sqrt(5)) == U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
torch_default_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def normalize_images(images: jax.Array, bgr: bool = False) -> jax.Array:
    """(B, S, S, 3) uint8 RGB -> float32 normalised with the ImageNet RGB statistics: the
    network's input, in training and inference alike.

    ``bgr=True`` reverses the channels first, reproducing the official input convention (BGR
    pixels normalised with the RGB statistics), for networks trained by the official code.
    """
    x = images.astype(jnp.float32) / 255.0
    if bgr:
        x = x[..., ::-1]
    return (x - IMAGENET_MEAN) / IMAGENET_STD


def _torch_bias_init(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


CONV_IMPLS = ("auto", "cpu", "xla")
DTYPES = ("float32", "bfloat16")
ENCODERS = ("resnet34",) + tuple(efficientnet.FAMILIES)


def conv_classes(impl: str):
    """(Conv, ConvTranspose) for a resolved ``net.conv_impl``: zebrajax's CPU backward
    (:mod:`zebrajax.model.cpu_conv`, the same parameters) or Flax's own.  ``ZebraPoseNet``
    resolves "auto" to the CPU one on the CPU backend only: GPUs and TPUs keep the vendor
    convolutions."""
    if impl == "cpu":
        return cpu_conv.Conv, cpu_conv.ConvTranspose
    return nn.Conv, nn.ConvTranspose


def _bn(train: bool, name: str, dtype) -> nn.BatchNorm:
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, dtype=dtype,
                        name=name)


class BasicBlock(nn.Module):
    """ResNet basic block: conv3x3-BN-ReLU-conv3x3-BN + shortcut, ReLU (padding = dilation)."""

    features: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False
    dtype: jnp.dtype = jnp.float32
    conv_impl: str = "xla"  # resolved by ZebraPoseNet (see conv_classes)

    @nn.compact
    def __call__(self, x, train: bool):
        d = self.dilation
        Conv, _ = conv_classes(self.conv_impl)
        conv = lambda f, k, s, dil, name: Conv(  # noqa: E731
            f, (k, k), (s, s), padding=[(dil * (k // 2), dil * (k // 2))] * 2,
            kernel_dilation=(dil, dil), use_bias=False, kernel_init=torch_default_kernel_init,
            dtype=self.dtype, name=name)
        y = conv(self.features, 3, self.stride, d, "conv1")(x)
        y = nn.relu(_bn(train, "bn1", self.dtype)(y))
        y = conv(self.features, 3, 1, d, "conv2")(y)
        y = _bn(train, "bn2", self.dtype)(y)
        if self.downsample:
            x = Conv(self.features, (1, 1), (self.stride, self.stride), use_bias=False,
                        kernel_init=torch_default_kernel_init, dtype=self.dtype,
                        name="downsample_conv")(x)
            x = _bn(train, "downsample_bn", self.dtype)(x)
        return nn.relu(y + x)


class UpBlock(nn.Module):
    """ConvTranspose 3x3/2 (pad 1, output_padding 1) -> BN -> ReLU, then 2 x (conv3x3-BN-ReLU)."""

    features: int
    dtype: jnp.dtype = jnp.float32
    conv_impl: str = "xla"  # resolved by ZebraPoseNet (see conv_classes)

    @nn.compact
    def __call__(self, x, train: bool):
        # PyTorch ConvTranspose2d(k=3, s=2, p=1, output_padding=1) == lax.conv_transpose with
        # explicit padding (k-1-p, k-1-p+output_padding) = (1, 2) and the transposed kernel.
        Conv, ConvTranspose = conv_classes(self.conv_impl)
        x = ConvTranspose(self.features, (3, 3), strides=(2, 2), padding=((1, 2), (1, 2)),
                             transpose_kernel=True, use_bias=False,
                             kernel_init=torch_default_kernel_init, dtype=self.dtype,
                             name="deconv")(x)
        x = nn.relu(_bn(train, "bn0", self.dtype)(x))
        for i in (1, 2):
            x = Conv(self.features, (3, 3), padding=[(1, 1), (1, 1)], use_bias=False,
                        kernel_init=torch_default_kernel_init, dtype=self.dtype,
                        name=f"conv{i}")(x)
            x = nn.relu(_bn(train, f"bn{i}", self.dtype)(x))
        return x


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling (each branch conv has a bias, then BN + ReLU)."""

    features: int = 256
    rates: Sequence[int] = (6, 12, 18)
    dtype: jnp.dtype = jnp.float32
    conv_impl: str = "xla"  # resolved by ZebraPoseNet (see conv_classes)

    @nn.compact
    def __call__(self, x, train: bool):
        cin = x.shape[-1]
        Conv, _ = conv_classes(self.conv_impl)

        def branch(y, k, rate, name, bn_name):
            pad = rate * (k // 2)
            y = Conv(self.features, (k, k), padding=[(pad, pad)] * 2,
                        kernel_dilation=(rate, rate), kernel_init=torch_default_kernel_init,
                        bias_init=_torch_bias_init(cin * k * k), dtype=self.dtype, name=name)(y)
            return nn.relu(_bn(train, bn_name, self.dtype)(y))

        outs = [branch(x, 1, 1, "conv_1x1_1", "bn_conv_1x1_1")]
        for i, r in enumerate(self.rates, start=1):
            outs.append(branch(x, 3, r, f"conv_3x3_{i}", f"bn_conv_3x3_{i}"))
        pooled = jnp.mean(x, axis=(1, 2), keepdims=True)
        pooled = branch(pooled, 1, 1, "conv_1x1_2", "bn_conv_1x1_2")
        outs.append(jnp.broadcast_to(pooled, outs[0].shape))  # bilinear upsampling of 1x1
        y = jnp.concatenate(outs, axis=-1)
        return branch(y, 1, 1, "conv_1x1_3", "bn_conv_1x1_3")


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """Network hyper-parameters: the ``net`` section of the config, whole (``NetConfig(**cfg.net)``;
    the defaults, the paper's, live in ``zebrajax.config.base()``)."""

    bits: int  # code length d
    radix: int  # 2: one logit per bit; r > 2: r logits per digit (radix ablation)
    base_width: int  # stem/layer1 width; layer2 2x, layer4 4x, layer5 8x, ASPP/decoder 4x
    blocks: tuple[int, int, int, int]  # layer1, layer2, layer4, layer5
    # Width of the two upsampling blocks; 0 = 4 x base_width (the paper's 256).  They run at 1/4
    # and 1/2 of the input resolution and cost most of a small network's time, so CPU configs
    # narrow them; published weights always have the paper's width.
    decoder_width: int
    aspp_rates: tuple[int, int, int]
    conv_impl: str  # "auto", "cpu" or "xla": how convolutions are computed (same values)
    # "resnet34" (the paper's), "efficientnet_b4" (the official BOP'22 network) or
    # "efficientnet_lite0"; for EfficientNets ``blocks`` is unused and ``base_width`` sets only
    # the ASPP (4x) and default decoder widths.
    encoder: str
    tail: str  # EfficientNet stages 4-7 at stride 1: "new" (the official) or "imagenet"
    tail_stages: int  # how many of EfficientNet stages 4-7 the tail keeps (4: the official)
    dtype: str  # compute dtype, "float32" or "bfloat16" (parameters stay float32)
    # 0: the paper's single head (``conv_1x1_4``, one object); K > 0: one head per object of a
    # multi-object network (``object_heads``: kernel (K, C, 1 + digits), bias (K, 1 + digits)),
    # each sample using its own object's (``obj_index``).  Set from the config's
    # ``objects_per_network`` by :meth:`from_config`, not a ``net`` key.
    heads: int = 0

    def __post_init__(self):
        object.__setattr__(self, "blocks", tuple(int(b) for b in self.blocks))
        object.__setattr__(self, "aspp_rates", tuple(int(r) for r in self.aspp_rates))
        if len(self.blocks) != 4:
            raise ValueError(f"net.blocks must list 4 stages, got {self.blocks}")
        if self.conv_impl not in CONV_IMPLS:
            raise ValueError(f"net.conv_impl must be one of {CONV_IMPLS}, got {self.conv_impl!r}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"net.encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.tail not in efficientnet.TAILS:
            raise ValueError(f"net.tail must be one of {efficientnet.TAILS}, got {self.tail!r}")
        if int(self.heads) != self.heads or self.heads < 0:
            raise ValueError(f"heads must be a non-negative integer, got {self.heads!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"net.dtype must be one of {DTYPES}, got {self.dtype!r}")
        if self.dtype == "bfloat16" and self.conv_impl == "cpu":
            raise ValueError("net.conv_impl='cpu' computes in float32 only: use conv_impl=auto "
                             "or xla with net.dtype=bfloat16")
        if not 1 <= self.tail_stages <= efficientnet.TAIL_STAGES:
            raise ValueError(f"net.tail_stages must be 1-{efficientnet.TAIL_STAGES}, got "
                             f"{self.tail_stages}")
        self.num_digits  # noqa: B018  (raises for an impossible bits / radix pair)

    @classmethod
    def from_config(cls, cfg) -> "NetConfig":
        return cls(**cfg.net, heads=num_heads(cfg))

    @classmethod
    def from_defaults(cls, **changes) -> "NetConfig":
        """``config.base()``'s network (the paper's) with ``changes``."""
        return cls(**{**config.base().net, **changes})

    @property
    def decoder_features(self) -> int:
        return self.decoder_width or 4 * self.base_width

    @property
    def num_digits(self) -> int:
        s = int(self.radix).bit_length() - 1
        if self.radix < 2 or 1 << s != self.radix or self.bits % s:
            raise ValueError(f"radix {self.radix} does not divide {self.bits} bits into digits")
        return self.bits // s


def num_heads(cfg) -> int:
    """The ``heads`` of a config's network: 0 for the paper's one network per object
    (``objects_per_network = "one"``), else one head per object of ``cfg.objects``."""
    mode = cfg.get("objects_per_network", "one")
    if mode not in config.OBJECTS_PER_NETWORK:
        raise ValueError(f"objects_per_network must be one of {config.OBJECTS_PER_NETWORK}, got "
                         f"{mode!r}")
    return len(cfg.objects) if mode == "all" else 0


def object_index(obj_ids: jax.Array, objects) -> jax.Array:
    """(B,) obj ids -> (B,) int32 head indices: the position of each id in ``objects`` (the
    config's order).  Ids must be among ``objects`` (training data always are)."""
    table = jnp.asarray(tuple(int(o) for o in objects), jnp.int32)
    return jnp.argmax(jnp.asarray(obj_ids, jnp.int32)[:, None] == table[None, :],
                      axis=1).astype(jnp.int32)


class ObjectHeads(nn.Module):
    """K 1x1 output convolutions, one per object; sample b uses head ``index[b]``.

    Only the gathered head is computed: y_b = x_b W_{index[b]} + c_{index[b]}, each head
    initialised like a PyTorch 1x1 conv of ``cin`` inputs (as ``conv_1x1_4``)."""

    num: int
    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, index):
        cin = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.variance_scaling(
            1.0 / 3.0, "fan_in", "uniform", in_axis=-2, out_axis=-1, batch_axis=(0,)),
            (self.num, cin, self.features))
        bias = self.param("bias", _torch_bias_init(cin), (self.num, self.features))
        w = jnp.take(kernel, index, axis=0).astype(self.dtype)  # (B, C, O)
        y = jnp.einsum("bhwc,bco->bhwo", x.astype(self.dtype), w)
        return y + jnp.take(bias, index, axis=0).astype(self.dtype)[:, None, None, :]


class ZebraPoseNet(nn.Module):
    """The encoder-decoder.  ``__call__(x, train, obj_index)`` -> {"mask": logits, "codes":
    logits}; ``obj_index`` (B,) int, each sample's head, is needed only with ``heads > 0``."""

    config: NetConfig
    dtype: jnp.dtype | None = None  # None: the config's net.dtype

    @property
    def compute_dtype(self):
        return jnp.dtype(self.config.dtype) if self.dtype is None else jnp.dtype(self.dtype)

    @nn.compact
    def __call__(self, x, train: bool = False, obj_index=None):
        cfg = self.config
        w = cfg.base_width
        if x.ndim != 4 or x.shape[-1] != 3 or x.shape[1] % 8 or x.shape[2] % 8:
            raise ValueError(f"input must be (B, H, W, 3) with H, W multiples of 8, got {x.shape}")
        dt = self.compute_dtype
        x = x.astype(dt)
        impl = resolve_conv_impl(cfg.conv_impl, dt)
        Conv, _ = conv_classes(impl)
        if cfg.encoder == "resnet34":
            x, x_64, x_128 = self._resnet(x, train, impl)
        else:  # the modules are this network's own (names features_*, final_*)
            x, x_64, x_128 = efficientnet.encoder(
                x, efficientnet.family(cfg.encoder), train, tail=cfg.tail, conv_impl=impl,
                dtype=dt, tail_stages=cfg.tail_stages)
        x = ASPP(4 * w, tuple(cfg.aspp_rates), dtype=dt, conv_impl=impl,
                 name="aspp")(x, train)
        x = UpBlock(cfg.decoder_features, dtype=dt, conv_impl=impl,
                    name="upsample_1")(x, train)
        x = jnp.concatenate([x, x_64], axis=-1)
        x = UpBlock(cfg.decoder_features, dtype=dt, conv_impl=impl,
                    name="upsample_2")(x, train)
        x = jnp.concatenate([x, x_128], axis=-1)
        cin = x.shape[-1]
        head = lambda f, name: Conv(  # noqa: E731
            f, (1, 1), kernel_init=torch_default_kernel_init, bias_init=_torch_bias_init(cin),
            dtype=dt, name=name)
        n = cfg.num_digits
        if cfg.heads:
            if obj_index is None or jnp.shape(obj_index) != (x.shape[0],):
                raise ValueError(f"a network with {cfg.heads} object heads needs obj_index of "
                                 f"shape ({x.shape[0]},), got "
                                 f"{None if obj_index is None else jnp.shape(obj_index)}")
            y = ObjectHeads(cfg.heads, 1 + n * (cfg.radix if cfg.radix > 2 else 1),
                            dtype=dt, name="object_heads")(
                x, jnp.asarray(obj_index, jnp.int32)).astype(jnp.float32)
            codes = y[..., 1:]
            if cfg.radix > 2:
                codes = codes.reshape(codes.shape[:-1] + (n, cfg.radix))
            return {"mask": y[..., 0], "codes": codes}
        if cfg.radix == 2:
            y = head(1 + n, "conv_1x1_4")(x).astype(jnp.float32)
            return {"mask": y[..., 0], "codes": y[..., 1:]}
        mask = head(1, "conv_1x1_4_mask")(x).astype(jnp.float32)[..., 0]
        codes = head(n * cfg.radix, "conv_1x1_4_code")(x).astype(jnp.float32)
        return {"mask": mask, "codes": codes.reshape(codes.shape[:-1] + (n, cfg.radix))}

    def _resnet(self, x, train: bool, impl: str):
        """The official ResNet-34 OS8 encoder -> (x at stride 8, x_64, x_128)."""
        cfg, w, dt = self.config, self.config.base_width, self.compute_dtype
        Conv, _ = conv_classes(impl)
        # resnet_layer_1: stem -> x_128 (stride 2)
        x = Conv(w, (7, 7), (2, 2), padding=[(3, 3), (3, 3)], use_bias=False,
                 kernel_init=torch_default_kernel_init, dtype=dt, name="stem_conv")(x)
        x_128 = nn.relu(_bn(train, "stem_bn", self.compute_dtype)(x))
        # resnet_layer_2: maxpool 3x3/2 (pad 1) + layer1 -> x_64
        x = nn.max_pool(x_128, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        for i in range(cfg.blocks[0]):
            x = BasicBlock(w, dtype=dt, conv_impl=impl, name=f"layer1_{i}")(x, train)
        x_64 = x
        # resnet_layer_3: layer2 (stride 2)
        for i in range(cfg.blocks[1]):
            x = BasicBlock(2 * w, stride=2 if i == 0 else 1, downsample=i == 0, dtype=dt,
                           conv_impl=impl, name=f"layer2_{i}")(x, train)
        # New dilated stages at output stride 8.
        for i in range(cfg.blocks[2]):
            x = BasicBlock(4 * w, dilation=2, downsample=i == 0, dtype=dt,
                           conv_impl=impl, name=f"layer4_{i}")(x, train)
        for i in range(cfg.blocks[3]):
            x = BasicBlock(8 * w, dilation=4, downsample=i == 0, dtype=dt,
                           conv_impl=impl, name=f"layer5_{i}")(x, train)
        return x, x_64, x_128


def resolve_conv_impl(impl: str, dtype) -> str:
    """``net.conv_impl`` resolved: "auto" is "cpu" on the CPU backend in float32, else "xla"
    (bfloat16 always computes with XLA's convolutions)."""
    if impl != "auto":
        return impl
    cpu = jax.default_backend() == "cpu" and jnp.dtype(dtype) == jnp.float32
    return "cpu" if cpu else "xla"


def make_net(cfg) -> ZebraPoseNet:
    """The network of a config (its ``net`` section, ``net.dtype`` the compute dtype)."""
    return ZebraPoseNet(NetConfig.from_config(cfg), dtype=jnp.dtype(cfg.net.dtype))


def init_variables(net: ZebraPoseNet, rng: jax.Array, input_size: int = 256):
    """{"params": ..., "batch_stats": ...} for a (1, S, S, 3) input."""
    x = jnp.zeros((1, input_size, input_size, 3), jnp.float32)
    index = jnp.zeros((1,), jnp.int32) if net.config.heads else None
    return net.init(rng, x, train=False, obj_index=index)


def abstract_variables(net: ZebraPoseNet, input_size: int = 256):
    """Shapes and dtypes (ShapeDtypeStructs) of :func:`init_variables`, without computing them:
    what a checkpoint's ``variables`` are restored into."""
    return jax.eval_shape(lambda k: init_variables(net, k, input_size), jax.random.key(0))


def count_params(params) -> int:
    return int(sum(p.size for p in jax.tree.leaves(params)))

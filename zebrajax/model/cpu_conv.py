"""Convolutions with a backward pass that is fast on XLA:CPU (drop-in for Flax ``nn.Conv``).

XLA's CPU backend runs the forward convolutions of the network, and the input-gradient
convolutions autodiff emits, about as fast as PyTorch; the kernel-gradient convolutions (the
input convolved with the output cotangent as the kernel) are 2-5x slower for the wide layers, and
for a transposed convolution (``nn.ConvTranspose``: its kernel gradient is a convolution with
dilated inputs) 100-1000x slower: at the paper's size they take ~90 % of a training step.  This
module computes the same mathematical values with a :func:`jax.custom_vjp`:

- forward: XLA's own ``lax.conv_general_dilated`` (unchanged), or, for 1x1 kernels, one matrix
  product;
- weight gradient: for wide layers on large maps, k*k matrix products, one per kernel tap:
  dK[i, j] = x_shifted(i, j)^T dy over batch x height x width, where x_shifted(i, j) is a
  strided / dilated slice of the padded input (2-3.5x faster than XLA's kernel-gradient
  convolution there, and 100-250x faster for the decoder's transposed convolutions, whose
  kernel gradient XLA:CPU runs as a convolution of 4x-dilated inputs); XLA's own below that;
- input gradient: XLA's own transposed convolution (as fast as the forward on XLA:CPU), for
  1x1 kernels one matrix product; ``input_grad="col2im"`` (one matrix product of the cotangent
  with the kernel, then the k*k taps added into the padded input with ``lax.pad``, interior
  padding = stride - 1) is kept as an option: it was no faster for 3x3 / 7x7 kernels.

Kernel taps that only ever see padding (a dilation larger than the feature map, as the ASPP
rates 12 / 18 on the quick-start network's 8x8 map) are dropped statically, in the forward and
both gradients: the convolution equals one with the smaller kernel and less padding; the dropped
taps get an exact zero gradient, as under autodiff.

Public API (NHWC inputs, HWIO kernels, ``feature_group_count = 1``; anything else falls back to
``lax`` unchanged):

- :func:`conv_general_dilated` -- same signature as ``lax.conv_general_dilated``; pass it as
  ``nn.Conv(..., conv_general_dilated=cpu_conv.conv_general_dilated)``;
- :data:`Conv` -- ``functools.partial(nn.Conv, conv_general_dilated=conv_general_dilated)``;
- :func:`conv_transpose` -- same signature as ``lax.conv_transpose`` (explicit padding);
- :class:`ConvTranspose` -- ``nn.ConvTranspose`` with the same fields and parameters
  (checkpoint-compatible) computed by :func:`conv_transpose`;
- :func:`depthwise_conv` -- a depthwise convolution (the EfficientNet encoders), as k*k shifted
  products with a per-sample kernel gradient (XLA:CPU's grouped convolutions are 10-50x slower).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

NHWC = ("NHWC", "HWIO", "NHWC")


@dataclasses.dataclass(frozen=True)
class _Spec:
    """A 2-D NHWC/HWIO convolution with lhs_dilation 1 and one feature group."""

    in_hw: tuple[int, int]
    k_hw: tuple[int, int]
    strides: tuple[int, int]
    padding: tuple[tuple[int, int], tuple[int, int]]
    dilation: tuple[int, int]
    precision: Any = None
    preferred_element_type: Any = None
    kernel_grad: str = "auto"  # "auto" | "taps" | "xla"
    input_grad: str = "auto"  # "auto" | "col2im" | "xla"

    @property
    def out_hw(self) -> tuple[int, int]:
        return tuple((n + lo + hi - d * (k - 1) - 1) // s + 1 for n, k, s, (lo, hi), d in zip(
            self.in_hw, self.k_hw, self.strides, self.padding, self.dilation))


def _valid_taps(n: int, k: int, s: int, lo: int, d: int, n_out: int) -> tuple[int, int]:
    """[first, last] kernel taps along one axis whose input rows are not all padding."""
    valid = [i for i in range(k)
             if any(0 <= o * s + i * d - lo < n for o in range(n_out))]
    if not valid:  # the output sees only padding: keep one tap (its gradient is zero anyway)
        return 0, 0
    return valid[0], valid[-1]


def _trim(spec: _Spec):
    """(trimmed spec, ((a_h, b_h), (a_w, b_w)) tap ranges kept)."""
    ranges, pads = [], []
    for n, k, s, (lo, hi), d, no in zip(spec.in_hw, spec.k_hw, spec.strides, spec.padding,
                                        spec.dilation, spec.out_hw):
        a, b = _valid_taps(n, k, s, lo, d, no)
        ranges.append((a, b))
        pads.append((lo - a * d, hi - (k - 1 - b) * d))
    k_hw = tuple(b - a + 1 for a, b in ranges)
    dil = tuple(d if kk > 1 else 1 for d, kk in zip(spec.dilation, k_hw))
    trimmed = dataclasses.replace(spec, k_hw=k_hw, padding=tuple(pads), dilation=dil)
    assert trimmed.out_hw == spec.out_hw, (spec, trimmed)
    return trimmed, tuple(ranges)


def _dot(a, b, contract, spec: _Spec):
    """a . b contracting a's last-n axes with b's first-n axes (``contract`` = n)."""
    dims = ((tuple(range(a.ndim - contract, a.ndim)), tuple(range(contract))), ((), ()))
    return lax.dot_general(a, b, dims, precision=spec.precision,
                           preferred_element_type=spec.preferred_element_type)


def _pad_input(x, spec: _Spec):
    """x padded by spec.padding (negative = cropped), NHWC."""
    (ph, qh), (pw, qw) = spec.padding
    return lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (ph, qh, 0), (pw, qw, 0), (0, 0, 0)))


def _taps(x, spec: _Spec):
    """The kh*kw slices of the padded input each output pixel sees: [(N, Ho, Wo, C)]."""
    xp = _pad_input(x, spec)
    (ho, wo), (sh, sw), (dh, dw) = spec.out_hw, spec.strides, spec.dilation
    out = []
    for i in range(spec.k_hw[0]):
        for j in range(spec.k_hw[1]):
            start = (0, i * dh, j * dw, 0)
            limit = (x.shape[0], i * dh + (ho - 1) * sh + 1, j * dw + (wo - 1) * sw + 1,
                     x.shape[3])
            out.append(lax.slice(xp, start, limit, (1, sh, sw, 1)))
    return out


def _is_1x1(spec: _Spec) -> bool:
    return spec.k_hw == (1, 1)


# --- the three pieces -------------------------------------------------------------------------


# XLA:CPU's convolutions slow down on tensors much larger than the caches: at the paper's
# decoder (4 x 128 x 128 x 256, 64 MiB) the forward and the input gradient ran at 139-140
# GFLOP/s, one sample at a time at 159-172 (benchmarks/RESULTS.md, issue 26).  Convolutions whose
# input or output exceeds SPLIT_BYTES are run on batch chunks of at most that size.
SPLIT_BYTES = 32 * 2**20


def _batch_chunks(n: int, per_sample_bytes: int) -> list[tuple[int, int]]:
    """[(start, stop)] splitting a batch of n so that each chunk holds at most SPLIT_BYTES (at
    least one sample); one chunk where the whole batch fits or SPLIT_BYTES is 0."""
    if SPLIT_BYTES <= 0 or n * per_sample_bytes <= SPLIT_BYTES:
        return [(0, n)]
    per = max(1, SPLIT_BYTES // per_sample_bytes)
    return [(i, min(n, i + per)) for i in range(0, n, per)]


def _split_batch(f, a, out_sample_bytes: int):
    """f(a) computed on batch chunks of ``a`` (see SPLIT_BYTES) and concatenated."""
    n = a.shape[0]
    per = max(int(a.size // n) * a.dtype.itemsize, out_sample_bytes)
    chunks = _batch_chunks(n, per)
    if len(chunks) == 1:
        return f(a)
    return jnp.concatenate([f(a[i:j]) for i, j in chunks], axis=0)


def _forward(x, k, spec: _Spec):
    if _is_1x1(spec):
        return _dot(_taps(x, spec)[0], k[0, 0], 1, spec)
    out_bytes = spec.out_hw[0] * spec.out_hw[1] * k.shape[3] * x.dtype.itemsize
    return _split_batch(lambda xs: _lax_conv(xs, k, spec), x, out_bytes)


def _lax_conv(x, k, spec: _Spec):
    return lax.conv_general_dilated(
        x, k, spec.strides, spec.padding, rhs_dilation=spec.dilation, dimension_numbers=NHWC,
        precision=spec.precision, preferred_element_type=spec.preferred_element_type)


def _kernel_grad_impl(spec: _Spec, cin: int, cout: int, batch: int) -> str:
    """"taps" (k*k matrix products over batch x height x width) or "xla" (autodiff's
    convolution); 1x1 kernels: always one matrix product.  Measured on a 2-core Xeon
    (benchmarks/bench_vs_torch.py --layers): XLA's kernel-gradient convolution is fine for narrow
    layers and small maps, 2-3.5x slower than the matrix products for Cin x Cout >= 128 x 128 on
    maps of >= 2048 pixels per batch."""
    if spec.kernel_grad != "auto":
        return spec.kernel_grad
    if _is_1x1(spec):
        return "taps"
    m = batch * spec.out_hw[0] * spec.out_hw[1]
    return "taps" if cin * cout >= 128 * 128 and m >= 2048 else "xla"


def _grad_kernel(x, dy, spec: _Spec, kernel_dtype):
    """dL/dK (kh, kw, C, O)."""
    kh, kw = spec.k_hw
    c, o = x.shape[3], dy.shape[3]
    if _kernel_grad_impl(spec, c, o, x.shape[0]) == "xla":
        k_aval = jax.ShapeDtypeStruct((kh, kw, c, o), kernel_dtype)
        (dk,) = jax.linear_transpose(lambda k: _lax_conv(x, k, spec), k_aval)(dy)
        return dk
    # sum over taps (i, j): x_shifted(i, j)^T dy, each one (C x M) (M x O) product, M = N Ho Wo.
    m = dy.shape[0] * dy.shape[1] * dy.shape[2]
    dy2 = dy.reshape(m, o)
    parts = [lax.dot_general(t.reshape(m, c), dy2, (((0,), (0,)), ((), ())),
                             precision=spec.precision,
                             preferred_element_type=spec.preferred_element_type)
             for t in _taps(x, spec)]
    dk = parts[0] if len(parts) == 1 else jnp.stack(parts)
    return dk.reshape(kh, kw, c, o).astype(kernel_dtype)


def _grad_input(dy, k, spec: _Spec, x_shape, x_dtype):
    """dL/dx (N, H, W, C): "auto" = col2im (one matrix product) for 1x1 kernels, else
    autodiff's transposed convolution (XLA runs it about as fast as the forward: for stride 1 an
    ordinary convolution, for strides > 1 one with ``lhs_dilation``; col2im measured 1.0-1.4x
    slower for the strided 3x3 / 7x7 layers and the decoder's transposed convolutions at the
    paper's size)."""
    impl = spec.input_grad
    if impl == "auto":
        impl = "col2im" if _is_1x1(spec) else "xla"
    if impl == "col2im":
        return _grad_input_col2im(dy, k, spec, x_shape).astype(x_dtype)
    in_bytes = x_shape[1] * x_shape[2] * x_shape[3] * jnp.dtype(x_dtype).itemsize

    def transpose(dys):
        aval = jax.ShapeDtypeStruct((dys.shape[0],) + tuple(x_shape[1:]), x_dtype)
        return jax.linear_transpose(lambda x: _lax_conv(x, k, spec), aval)(dys)[0]

    return _split_batch(transpose, dy, in_bytes)


def _grad_input_col2im(dy, k, spec: _Spec, x_shape):
    """dL/dx = col2im(dy K^T): one matrix product, then each tap added at its strided place."""
    kh, kw = spec.k_hw
    (ph, qh), (pw, qw) = spec.padding
    hp, wp = x_shape[1] + ph + qh, x_shape[2] + pw + qw
    (ho, wo), (sh, sw), (dh, dw) = spec.out_hw, spec.strides, spec.dilation
    # (N, Ho, Wo, kh, kw, C)
    cols = _dot(dy, jnp.moveaxis(k, 3, 0), 1, spec)
    zero = jnp.zeros((), cols.dtype)
    total = None
    for i in range(kh):
        for j in range(kw):
            top, left = i * dh, j * dw
            part = lax.pad(cols[:, :, :, i, j, :], zero, (
                (0, 0, 0), (top, hp - top - (ho - 1) * sh - 1, sh - 1),
                (left, wp - left - (wo - 1) * sw - 1, sw - 1), (0, 0, 0)))
            total = part if total is None else total + part
    # Undo the padding (a negative pad = a crop there; the cropped rows get zero gradient).
    return lax.pad(total, zero, ((0, 0, 0), (-ph, -qh, 0), (-pw, -qw, 0), (0, 0, 0)))


# --- the custom_vjp convolution ---------------------------------------------------------------


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv(x, k, spec: _Spec):
    return _forward(x, k, spec)


def _conv_fwd(x, k, spec):
    return _forward(x, k, spec), (x, k)


def _conv_bwd(spec, res, dy):
    x, k = res
    return _grad_input(dy, k, spec, x.shape, x.dtype), _grad_kernel(x, dy, spec, k.dtype)


_conv.defvjp(_conv_fwd, _conv_bwd)


def _conv_trimmed(x, k, spec: _Spec):
    """_conv with the all-padding kernel taps removed (their gradient is an exact zero)."""
    trimmed, ((ah, bh), (aw, bw)) = _trim(spec)
    if trimmed.k_hw == spec.k_hw:
        return _conv(x, k, spec)
    # Slicing the kernel: autodiff pads the kernel gradient back with zeros.
    return _conv(x, k[ah:bh + 1, aw:bw + 1], trimmed)


def _pairs(v, n=2):
    if v is None:
        return (1,) * n
    if isinstance(v, int):
        return (v,) * n
    return tuple(int(a) for a in v)


def _is_nhwc(lhs, rhs, dimension_numbers) -> bool:
    if lhs.ndim != 4 or rhs.ndim != 4:
        return False
    want = lax.conv_dimension_numbers(lhs.shape, rhs.shape, NHWC)
    got = lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers)
    return got == want


def conv_general_dilated(lhs, rhs, window_strides: Sequence[int], padding,
                         lhs_dilation: Sequence[int] | None = None,
                         rhs_dilation: Sequence[int] | None = None, dimension_numbers=None,
                         feature_group_count: int = 1, batch_group_count: int = 1,
                         precision=None, preferred_element_type=None, *,
                         kernel_grad: str = "auto", input_grad: str = "auto"):
    """``lax.conv_general_dilated`` with the XLA:CPU-friendly backward pass (module docstring).

    Handled: 2-D, NHWC / HWIO / NHWC (Flax ``nn.Conv``'s layout), ``lhs_dilation`` 1, one
    feature and batch group, any strides, ``rhs_dilation``, explicit or string padding; other
    cases are passed to ``lax.conv_general_dilated`` unchanged.  Same values as ``lax`` (up to
    float rounding); gradients equal autodiff's.

    ``kernel_grad``: "auto" (default: matrix products for 1x1 kernels and for wide layers on
    large maps, else XLA's), "taps" or "xla"; ``input_grad``: "auto" (col2im for 1x1 kernels
    and strides > 1, else XLA's transposed convolution), "col2im" or "xla".
    """
    if (not _is_nhwc(lhs, rhs, dimension_numbers) or feature_group_count != 1
            or batch_group_count != 1 or any(d != 1 for d in _pairs(lhs_dilation))
            or lhs.dtype != rhs.dtype):
        return lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
            feature_group_count, batch_group_count, precision, preferred_element_type)
    strides = _pairs(window_strides)
    dilation = _pairs(rhs_dilation)
    if isinstance(padding, str):
        k_eff = [d * (k - 1) + 1 for d, k in zip(dilation, rhs.shape[:2])]
        padding = lax.padtype_to_pads(lhs.shape[1:3], k_eff, strides, padding)
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    spec = _Spec(tuple(lhs.shape[1:3]), tuple(rhs.shape[:2]), strides, padding, dilation,
                 precision, preferred_element_type, kernel_grad, input_grad)
    if min(spec.out_hw) < 1:
        return lax.conv_general_dilated(lhs, rhs, strides, padding, rhs_dilation=dilation,
                                        dimension_numbers=NHWC, precision=precision,
                                        preferred_element_type=preferred_element_type)
    return _conv_trimmed(lhs, rhs, spec)


Conv = functools.partial(nn.Conv, conv_general_dilated=conv_general_dilated)


# --- transposed convolution -------------------------------------------------------------------


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_t(x, k, spec: _Spec, z_shape, z_dtype):
    """The adjoint of conv(., k, spec) (k in HWIO of that convolution) applied to x."""
    return _grad_input(x, k, spec, z_shape, z_dtype)


def _conv_t_fwd(x, k, spec, z_shape, z_dtype):
    return _conv_t(x, k, spec, z_shape, z_dtype), (x, k)


def _conv_t_bwd(spec, z_shape, z_dtype, res, dz):
    x, k = res
    # y = A^T x with A = conv(., k): dx = A dz; dk = (the kernel gradient of A at input dz,
    # cotangent x).
    return (_forward(dz, k, spec).astype(x.dtype), _grad_kernel(dz, x, spec, k.dtype))


_conv_t.defvjp(_conv_t_fwd, _conv_t_bwd)


def conv_transpose(lhs, rhs, strides: Sequence[int], padding,
                   rhs_dilation: Sequence[int] | None = None, dimension_numbers=None,
                   transpose_kernel: bool = False, precision=None, preferred_element_type=None,
                   *, kernel_grad: str = "auto", input_grad: str = "auto"):
    """``lax.conv_transpose`` (explicit padding, NHWC / HWIO) as the adjoint of a strided
    convolution: forward = col2im, input gradient = the strided convolution, kernel gradient =
    im2col matrix product.  Other cases are passed to ``lax.conv_transpose``.

    Flax's ``nn.ConvTranspose(..., padding=((1, 2), (1, 2)), strides=(2, 2),
    transpose_kernel=True)`` (PyTorch's ``ConvTranspose2d(k=3, s=2, p=1, output_padding=1)``)
    is ``conv_transpose(x, kernel, (2, 2), ((1, 2), (1, 2)), transpose_kernel=True)``.
    ``input_grad`` / ``kernel_grad`` are those of the strided convolution: ``input_grad`` picks
    this function's forward (col2im, or "xla": XLA's ``lhs_dilation`` convolution).
    """
    dn_ok = dimension_numbers is None or _is_nhwc(lhs, rhs, dimension_numbers)
    if isinstance(padding, str) or not dn_ok or lhs.ndim != 4 or lhs.dtype != rhs.dtype:
        return lax.conv_transpose(lhs, rhs, strides, padding, rhs_dilation, dimension_numbers,
                                  transpose_kernel, precision, preferred_element_type)
    strides = _pairs(strides)
    dilation = _pairs(rhs_dilation)
    # lax.conv_transpose = conv(x, k', stride 1, padding (a, b), lhs_dilation=s) with
    # k' = flip(swap(rhs)) if transpose_kernel else rhs.  It is the adjoint of the strided
    # convolution A = conv(., K, stride s, padding (k_eff - 1 - a, ...)) with K = rhs
    # (transpose_kernel) or flip(swap(rhs)); A's input is the transposed convolution's output.
    kernel = rhs if transpose_kernel else jnp.swapaxes(rhs[::-1, ::-1], 2, 3)
    z_hw, pads = [], []
    for n, kk, s, d, (a, b) in zip(lhs.shape[1:3], kernel.shape[:2], strides, dilation, padding):
        ke = d * (kk - 1) + 1
        z = (n - 1) * s + 1 + a + b - ke + 1
        lo = ke - 1 - a
        hi = (n - 1) * s + ke - z - lo
        z_hw.append(z)
        pads.append((lo, hi))
    if min(z_hw) < 1:
        return lax.conv_transpose(lhs, rhs, strides, padding, rhs_dilation, dimension_numbers,
                                  transpose_kernel, precision, preferred_element_type)
    spec = _Spec(tuple(z_hw), tuple(kernel.shape[:2]), strides, tuple(pads), dilation, precision,
                 preferred_element_type, kernel_grad, input_grad)
    assert spec.out_hw == tuple(lhs.shape[1:3]), (spec, lhs.shape)
    z_shape = (lhs.shape[0], z_hw[0], z_hw[1], kernel.shape[2])
    out_dtype = preferred_element_type or lhs.dtype
    return _conv_t(lhs, kernel, spec, z_shape, jnp.dtype(out_dtype))


class ConvTranspose(nn.ConvTranspose):
    """``nn.ConvTranspose`` (same fields, same ``kernel`` / ``bias`` parameters) computed by
    :func:`conv_transpose`.  Supports what the ZebraPose decoder uses: explicit or string
    padding (not ``CIRCULAR``), no ``mask``."""

    @nn.compact
    def __call__(self, inputs):
        if self.mask is not None or self.padding == "CIRCULAR":
            raise NotImplementedError("cpu_conv.ConvTranspose: mask / CIRCULAR padding")
        ksize = (tuple(self.kernel_size) if not isinstance(self.kernel_size, int)
                 else (self.kernel_size,) * (inputs.ndim - 2))
        nd = len(ksize)
        strides = _pairs(self.strides, nd)
        dilation = _pairs(self.kernel_dilation, nd)
        cin = jnp.shape(inputs)[-1]
        kshape = ksize + ((self.features, cin) if self.transpose_kernel else (cin, self.features))
        kernel = self.param("kernel", self.kernel_init, kshape, self.param_dtype)
        bias = (self.param("bias", self.bias_init, (self.features,), self.param_dtype)
                if self.use_bias else None)
        inputs, kernel, bias = self.promote_dtype(inputs, kernel, bias, dtype=self.dtype)
        padding = nn.linear.canonicalize_padding(self.padding, nd)
        if not isinstance(padding, str):
            padding = tuple(tuple(p) for p in padding)
        y = conv_transpose(inputs, kernel, strides, padding, rhs_dilation=dilation,
                           transpose_kernel=self.transpose_kernel, precision=self.precision,
                           preferred_element_type=self.preferred_element_type)
        if bias is not None:
            y = y + bias.reshape((1,) * (y.ndim - 1) + (-1,))
        return y


# --------------------------------------------------------------------------------------------
# Depthwise convolutions (the EfficientNet encoders).
# --------------------------------------------------------------------------------------------


def _dw_taps(x, w, k: int, s: int, d: int, padding):
    """sum over the k*k taps of a strided slice of the padded input times the tap's weights."""
    (ph, qh), (pw, qw) = padding
    xp = lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (ph, qh, 0), (pw, qw, 0), (0, 0, 0)))
    n, hp, wp, c = xp.shape
    ho, wo = (hp - d * (k - 1) - 1) // s + 1, (wp - d * (k - 1) - 1) // s + 1
    out = None
    for i in range(k):
        for j in range(k):
            tap = lax.slice(xp, (0, i * d, j * d, 0),
                            (n, i * d + (ho - 1) * s + 1, j * d + (wo - 1) * s + 1, c),
                            (1, s, s, 1)) * w[i, j, 0]
            out = tap if out is None else out + tap
    return out


def _dw_kernel_grad(x, dy, k: int, s: int, d: int, padding):
    """dK[i, j, 0, c] = sum over samples and pixels of tap (i, j) x dy, one sample at a time:
    each sample's input and cotangent stay in cache for all k*k taps (3-4x faster than the
    whole-batch reductions autodiff emits, on the large maps)."""
    (ph, qh), (pw, qw) = padding
    xp = lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (ph, qh, 0), (pw, qw, 0), (0, 0, 0)))
    n, _, _, c = xp.shape
    ho, wo = dy.shape[1:3]

    def body(b, acc):
        xb, db = xp[b], dy[b]
        taps = [jnp.sum(lax.slice(xb, (i * d, j * d, 0),
                                  (i * d + (ho - 1) * s + 1, j * d + (wo - 1) * s + 1, c),
                                  (s, s, 1)) * db, axis=(0, 1))
                for i in range(k) for j in range(k)]
        return acc + jnp.stack(taps)

    acc = lax.fori_loop(0, n, body, jnp.zeros((k * k, c), dy.dtype))
    return acc.reshape(k, k, 1, c)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def depthwise_conv(x, w, k: int, stride: int, dilation: int, padding):
    """A depthwise convolution, NHWC input, kernel (k, k, 1, C), explicit ((lo, hi), (lo, hi))
    padding: the same values as ``lax.conv_general_dilated(..., feature_group_count=C)``
    computed as a sum of k*k shifted products (XLA:CPU runs grouped convolutions, and their
    gradients, 10-50x slower than PyTorch); input gradient by autodiff of that sum, kernel
    gradient by :func:`_dw_kernel_grad`."""
    return _dw_taps(x, w, k, stride, dilation, padding)


def _depthwise_fwd(x, w, k, stride, dilation, padding):
    return _dw_taps(x, w, k, stride, dilation, padding), (x, w)


def _depthwise_bwd(k, stride, dilation, padding, res, dy):
    x, w = res
    dx = jax.vjp(lambda x: _dw_taps(x, w, k, stride, dilation, padding), x)[1](dy)[0]
    dw = _dw_kernel_grad(x, dy, k, stride, dilation, padding).astype(w.dtype)
    return dx, dw


depthwise_conv.defvjp(_depthwise_fwd, _depthwise_bwd)

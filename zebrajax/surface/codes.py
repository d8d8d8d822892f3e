"""Class ids <-> bit planes and radix-r digits.

A surface code is an unsigned integer id of ``bits`` bits.  Bit 1 (the first, coarsest split of the
hierarchical 2-means) is the most significant bit, so the id of a vertex is
``sum_i m_i * 2**(bits - i)`` with ``m_i`` its class at level ``i`` (ZebraPose §2.4).

A radix-``r`` view (``r = 2**s``) groups ``s`` consecutive bits into one digit, MSB digit first:
``0b11111110_11111111`` is the radix-256 digit pair ``(254, 255)``.  Every radix shares one id
space.

All functions work on NumPy arrays and on JAX arrays (they only use operators and ``astype``;
the array namespace is taken from the input), so the same code runs in the data pipeline and
under ``jax.jit``.
"""

from __future__ import annotations

import numpy as np

RADICES = (2, 4, 16, 256)
MAX_BITS = 24


def _xp(x):
    """The array namespace of ``x``: jax.numpy for JAX arrays, else NumPy."""
    if type(x).__module__.startswith(("jax", "jaxlib")):
        import jax.numpy as jnp

        return jnp
    return np


def check_bits(bits: int) -> int:
    """Validate a code length; returns it as int."""
    if isinstance(bits, bool) or not isinstance(bits, (int, np.integer)):
        raise ValueError(f"bits must be an integer, got {bits!r}")
    if not 1 <= int(bits) <= MAX_BITS:
        raise ValueError(f"bits must be in [1, {MAX_BITS}], got {bits}")
    return int(bits)


def digit_bits(radix: int) -> int:
    """log2(radix) for a power-of-two radix >= 2."""
    if isinstance(radix, bool) or not isinstance(radix, (int, np.integer)) or radix < 2:
        raise ValueError(f"radix must be a power of two >= 2, got {radix!r}")
    s = int(radix).bit_length() - 1
    if 1 << s != radix:
        raise ValueError(f"radix must be a power of two >= 2, got {radix}")
    return s


def num_digits(bits: int, radix: int) -> int:
    """Number of radix-``radix`` digits of a ``bits``-bit code (``bits`` must divide evenly)."""
    bits = check_bits(bits)
    s = digit_bits(radix)
    if bits % s:
        raise ValueError(
            f"a {bits}-bit code has no whole radix-{radix} view: {bits} is not a multiple of "
            f"log2({radix}) = {s}"
        )
    return bits // s


def codes_to_digits(codes, bits: int, radix: int = 2):
    """Split ids into digits, MSB digit first.

    Args:
      codes: integer array (...,) of ids in [0, 2**bits).
      bits: code length.
      radix: power of two; ``radix=2`` gives bit planes.
    Returns:
      (..., bits // log2(radix)) array of the codes' dtype, values in [0, radix).
    """
    xp = _xp(codes)
    s = digit_bits(radix)
    n = num_digits(bits, radix)
    shifts = xp.asarray([s * (n - 1 - i) for i in range(n)], dtype=codes.dtype)
    return (codes[..., None] >> shifts) & xp.asarray(radix - 1, dtype=codes.dtype)


def digits_to_codes(digits, radix: int = 2, dtype=np.uint32):
    """Inverse of :func:`codes_to_digits`: (..., n) digits, MSB first -> (...,) ids."""
    xp = _xp(digits)
    s = digit_bits(radix)
    n = digits.shape[-1]
    if n * s > 32:
        raise ValueError(f"{n} radix-{radix} digits need {n * s} bits; at most 32 fit")
    weights = xp.asarray([1 << (s * (n - 1 - i)) for i in range(n)], dtype=dtype)
    return (digits.astype(dtype) * weights).sum(axis=-1).astype(dtype)


def logits_to_codes(code_logits, radix: int = 2):
    """Network code logits -> (...,) uint32 codes, MSB first (NumPy or JAX arrays).

    ``code_logits``: (..., n) bit logits for radix 2 (a bit is set where sigma(z) > 0.5, i.e.
    z > 0), or (..., n, radix) digit logits (argmax per digit).
    """
    xp = _xp(code_logits)
    digits = (code_logits > 0) if radix == 2 else xp.argmax(code_logits, axis=-1)
    return digits_to_codes(digits.astype(xp.uint32), radix)


def codes_to_bits(codes, bits: int):
    """(...,) ids -> (..., bits) bit planes (0/1), MSB first."""
    return codes_to_digits(codes, bits, 2)


def bits_to_codes(bitplanes, dtype=np.uint32):
    """(..., bits) 0/1 bit planes, MSB first -> (...,) ids."""
    return digits_to_codes(bitplanes, 2, dtype)


def truncate_codes(codes, bits: int, keep: int):
    """Keep the first ``keep`` (coarsest) bits of ``bits``-bit ids: ``codes >> (bits - keep)``.

    The result indexes the prefix table ``centers_{keep}`` of a surface encoding.
    """
    bits = check_bits(bits)
    if not 1 <= keep <= bits:
        raise ValueError(f"keep must be in [1, {bits}], got {keep}")
    return codes >> (bits - keep)

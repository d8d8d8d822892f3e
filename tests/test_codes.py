"""codes: ids <-> bit planes / radix digits, checked against Python integer arithmetic."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zebrajax.surface import codes


def _digits_by_string(code: int, bits: int, radix: int) -> list[int]:
    """Independent reference: the binary string cut into log2(radix)-character chunks."""
    s = format(code, f"0{bits}b")
    k = radix.bit_length() - 1
    return [int(s[i:i + k], 2) for i in range(0, bits, k)]


@given(st.integers(0, 2**16 - 1), st.sampled_from([2, 4, 16, 256]))
def test_digits_match_binary_string(code, radix):
    got = codes.codes_to_digits(np.array([code], np.uint32), 16, radix)[0]
    assert got.tolist() == _digits_by_string(code, 16, radix)


def test_paper_radix256_example():
    # zebrapose-reference §7.4: binary 11111110 11111111 is {254, 255} in radix 256.
    code = np.array([0b11111110_11111111], np.uint32)
    assert codes.codes_to_digits(code, 16, 256)[0].tolist() == [254, 255]
    assert codes.codes_to_bits(code, 16)[0].tolist() == [1] * 7 + [0] + [1] * 8


@settings(max_examples=50)
@given(st.lists(st.integers(0, 2**12 - 1), min_size=1, max_size=20), st.sampled_from([2, 4, 16]))
def test_round_trip(values, radix):
    c = np.array(values, np.uint32)
    d = codes.codes_to_digits(c, 12, radix)
    assert d.max() < radix
    np.testing.assert_array_equal(codes.digits_to_codes(d, radix), c)


def test_msb_first():
    bits = codes.codes_to_bits(np.array([1 << 15, 1], np.uint32), 16)
    assert bits[0, 0] == 1 and bits[0, 1:].sum() == 0
    assert bits[1, -1] == 1 and bits[1, :-1].sum() == 0


def test_truncate_is_prefix():
    c = np.array([0b1011_0110_0000_1111], np.uint32)
    assert codes.truncate_codes(c, 16, 4)[0] == 0b1011
    assert codes.truncate_codes(c, 16, 16)[0] == c[0]


def test_jax_arrays_supported():
    import jax.numpy as jnp

    c = jnp.array([0b1101, 0b0010], jnp.uint32)
    d = codes.codes_to_bits(c, 4)
    assert isinstance(d, type(c))
    assert d.tolist() == [[1, 1, 0, 1], [0, 0, 1, 0]]
    assert codes.bits_to_codes(d).tolist() == [13, 2]


@pytest.mark.parametrize("bits,radix,match", [
    (16, 3, "power of two"), (16, 1, "power of two"), (10, 16, "not a multiple"),
    (0, 2, r"\[1, 24\]"), (25, 2, r"\[1, 24\]"),
])
def test_bad_arguments(bits, radix, match):
    with pytest.raises(ValueError, match=match):
        codes.codes_to_digits(np.zeros(1, np.uint32), bits, radix)

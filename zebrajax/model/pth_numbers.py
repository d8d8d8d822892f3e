"""The NumPy numbers a PyTorch checkpoint may pickle, rebuilt without NumPy's unpickling.

The official ZebraPose trainer keeps ``best_score`` from ``np.mean(...)``, so its checkpoints
pickle a ``numpy.float64``: ``numpy._core.multiarray.scalar(numpy.dtype('f8', False, True) +
BUILD((3, '<', None, None, None, -1, -1, 0)), b'...8 bytes...')``.  :func:`make_dtype` and
:func:`rebuild_scalar` are what :mod:`zebrajax.model.pth`'s unpickler gives for those two
globals: the dtype from a fixed table (:data:`SCALAR_DTYPES`), the bytes checked against its
size, nothing else of NumPy's pickling.
"""

from __future__ import annotations

import types

import numpy as np

# numpy.dtype's pickled codes -> the dtypes whose scalars a checkpoint may hold (best_score is an
# np.mean(...), a numpy.float64).  Nothing else of numpy's pickling is read.
SCALAR_DTYPES = types.MappingProxyType({
    "f2": np.float16, "f4": np.float32, "f8": np.float64,
    "i1": np.int8, "i2": np.int16, "i4": np.int32, "i8": np.int64,
    "u1": np.uint8, "u2": np.uint16, "u4": np.uint32, "u8": np.uint64, "b1": np.bool_,
})
_DTYPE_STATE_TAIL = (None, None, None, -1, -1, 0)  # numpy's state of a plain dtype (version 3)


class _DType:
    """What ``numpy.dtype(code, align, copy)`` gives the unpickler: a code of
    :data:`SCALAR_DTYPES` and, after the one BUILD numpy's pickle applies, its byte order."""

    __slots__ = ("code", "order")

    def __init__(self, code: str):
        object.__setattr__(self, "code", code)
        object.__setattr__(self, "order", None)

    def __setattr__(self, name, value):
        raise TypeError("a pickle tried to set an attribute of a dtype")

    def __setstate__(self, state):
        if self.order is not None:
            raise TypeError("a pickle set the state of a dtype twice")
        if not (isinstance(state, tuple) and len(state) == 8 and state[0] == 3
                and state[1] in ("<", ">", "|", "=") and state[2:] == _DTYPE_STATE_TAIL):
            raise TypeError(f"unexpected numpy dtype state {repr(state)[:40]}")
        object.__setattr__(self, "order", state[1])

    def numpy(self) -> np.dtype:
        dt = np.dtype(SCALAR_DTYPES[self.code])
        order = self.order or "="
        return dt.newbyteorder(order) if order in "<>" and dt.itemsize > 1 else dt


def make_dtype(code, align=False, copy=True):
    """``numpy.dtype(code, align, copy)`` for the codes of :data:`SCALAR_DTYPES` only."""
    if not (isinstance(code, str) and code in SCALAR_DTYPES and isinstance(align, bool)
            and isinstance(copy, bool)):
        raise TypeError(f"numpy.dtype({repr(code)[:20]}) is not a number's dtype")
    return _DType(code)


def rebuild_scalar(dtype, data):
    """``numpy._core.multiarray.scalar(dtype, bytes)``: a NumPy number, its bytes checked
    against the dtype's size (a bool must be 0 or 1)."""
    if not isinstance(dtype, _DType) or dtype.order is None:
        raise TypeError("a numpy scalar without a number's dtype")
    dt = dtype.numpy()
    if not isinstance(data, bytes) or len(data) != dt.itemsize:
        n = len(data) if isinstance(data, bytes) else "?"
        raise TypeError(f"a numpy {dt.name} scalar of {n} bytes, not {dt.itemsize}")
    if dt.kind == "b" and data not in (b"\x00", b"\x01"):
        raise TypeError("a numpy bool scalar that is neither 0 nor 1")
    return np.frombuffer(data, dt)[0].astype(dt.newbyteorder("="))[()]

"""PyTorch weight files (``torch.save``) read without PyTorch, by a restricted unpickler.

:func:`load` returns the saved object with every tensor as a NumPy array (a C-contiguous copy of
its values; ``bfloat16`` as ``ml_dtypes.bfloat16``) and runs no code from the file: the pickle
may name only the tensor-rebuilding functions, the storage types and a few plain containers
(:data:`ALLOWED`); any other global is refused with :class:`UnsafePickleError` before it is
looked up (without a global, a pickle can only build strings, numbers, lists, tuples and dicts).

The two formats ``torch.save`` writes:

- zip (torch >= 1.6, the default): an uncompressed zip whose entries all lie in one folder
  ``<archive>/`` (``archive``, or the file's stem in older torch): ``data.pkl`` is the pickled
  object; ``data/<key>`` holds the bytes of storage ``key``; ``byteorder`` (``little`` or
  ``big``; little where absent) their byte order; ``version`` and ``.format_version`` the
  writer's versions.  A tensor pickles as ``torch._utils._rebuild_tensor_v2(storage,
  storage_offset, size, stride, requires_grad, backward_hooks[, metadata])`` (offset, size and
  stride in elements; an ``nn.Parameter`` wraps it in ``_rebuild_parameter(tensor,
  requires_grad, hooks)``), and the storage as the persistent id ``('storage', torch.FloatStorage,
  key, location, numel)``; tensors that view one storage name the same key.
- legacy (torch < 1.6, or ``_use_new_zipfile_serialization=False``; e.g. the Lite0 package's
  file): five pickles back to back (the magic number, the protocol version 1001, a dict of
  system facts, the object, the sorted list of storage keys) and then each storage, in that
  order, as an int64 element count and its bytes, both little-endian.  Its persistent ids are
  ``('storage', type, key, location, numel, view)``, ``view`` None or ``(view_key, offset,
  numel)`` (a slice of storage ``key``).

Refused with a clear error: TorchScript archives (``torch.jit.save``: ``constants.pkl``,
``code/``), PyTorch's old tar format, tensors of the newer dtypes (``_rebuild_tensor_v3``),
quantised or sparse tensors, and anything else that is not a tensor or a plain container.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import os
import pickle
import tarfile
import types
import zipfile

import ml_dtypes
import numpy as np

from zebrajax.model import pth_numbers as numbers

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # torch.serialization.MAGIC_NUMBER
LEGACY_PROTOCOL = 1001  # torch.serialization.PROTOCOL_VERSION
MAX_WHAT = 120  # characters of an error message after the file name

# Storage type (the name in the pickle) -> NumPy dtype of its elements.
STORAGE_DTYPES = types.MappingProxyType({
    "FloatStorage": np.dtype(np.float32),
    "DoubleStorage": np.dtype(np.float64),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
    "ComplexFloatStorage": np.dtype(np.complex64),
    "ComplexDoubleStorage": np.dtype(np.complex128),
    "UntypedStorage": np.dtype(np.uint8),  # bytes
})


class PthError(ValueError):
    """A file that is not a readable PyTorch state dict; the message names the file."""


class UnsafePickleError(PthError):
    """The file's pickle names a global outside :data:`ALLOWED` (nothing was run)."""


# --------------------------------------------------------------------------------------------
# What the unpickler builds.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _StorageType:
    dtype: np.dtype

    def __setstate__(self, state):  # (pickle's BUILD on it: refused, as on _Sealed)
        raise TypeError("a pickle tried to set the state of a storage type")


@dataclasses.dataclass(frozen=True, eq=False)
class _StorageRef:
    """Elements ``[offset, offset + numel)`` of storage ``key`` of ``total`` elements (all of
    them, except for a legacy view); the bytes are read after unpickling.  Unhashable, like
    :class:`_Tensor`."""

    key: str
    dtype: np.dtype
    total: int
    offset: int
    numel: int

    __hash__ = None

    def __setstate__(self, state):  # pickle's BUILD would write into the frozen __dict__
        raise TypeError("a pickle tried to set the state of a storage")


@dataclasses.dataclass(eq=False)
class _Tensor:
    """A tensor to build from its storage once the storages are read (unhashable: a tensor in
    a set is refused, as it cannot become an array there)."""

    storage: _StorageRef
    offset: int
    size: tuple
    stride: tuple

    __hash__ = None

    def __setstate__(self, state):  # pickle's BUILD would overwrite the checked geometry
        raise TypeError("a pickle tried to set the state of a tensor")


class _OrderedDict(collections.OrderedDict):
    """``collections.OrderedDict`` as the unpickler makes it: the one state a PyTorch state
    dict carries (``{"_metadata": ...}``, the modules' versions) is dropped, any other refused
    (BUILD would set attributes on the dict).  Given back as a plain ``OrderedDict``."""

    def __setstate__(self, state):
        if not (isinstance(state, dict) and set(state) <= {"_metadata"}):
            raise TypeError("a pickle tried to set the state of an OrderedDict")


@dataclasses.dataclass(frozen=True)
class _Marker:
    """A class the pickle may name but never call (``torch.Tensor`` in
    ``_rebuild_from_type_v2``)."""

    name: str

    def __setstate__(self, state):
        raise TypeError("a pickle tried to set the state of a class marker")


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    """``torch._utils._rebuild_tensor`` / ``_rebuild_tensor_v2`` (requires_grad, hooks and
    metadata are ignored)."""
    if not isinstance(storage, _StorageRef):
        raise TypeError(f"a tensor's storage is a {type(storage).__name__}")
    if not (_ints(size) and _ints(stride) and len(size) == len(stride)
            and _ints((storage_offset,))):
        raise TypeError(f"bad tensor geometry size={size!r} stride={stride!r}")
    return _Tensor(storage, int(storage_offset), tuple(int(s) for s in size),
                   tuple(int(s) for s in stride))


def _rebuild_parameter(data, *_ignored):
    """``_rebuild_parameter(data, requires_grad, hooks)`` and ``_rebuild_parameter_with_state(...,
    state)``: the tensor (Python attributes are dropped)."""
    if not isinstance(data, _Tensor):
        raise TypeError(f"a parameter's data is a {type(data).__name__}")
    return data


def _rebuild_from_type(func, new_type, args, _state):
    """``torch._tensor._rebuild_from_type_v2``: a tensor with Python attributes (dropped)."""
    if func not in (_TENSOR, _PARAMETER) or not isinstance(new_type, _Marker):
        raise TypeError("_rebuild_from_type_v2 of something other than a tensor")
    return func(*args)


def _ints(values) -> bool:
    return isinstance(values, tuple) and all(
        isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values)


def _encode(text, encoding="utf-8"):
    """``_codecs.encode``: how pickle protocol 2 writes ``bytes`` (latin-1 text only)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise TypeError("_codecs.encode other than the latin-1 of a str")
    return text.encode("latin-1")


class _Sealed:
    """A function the pickle may call, in a wrapper whose state cannot be set: pickle's BUILD
    opcode on a bare function would set its attributes (``__defaults__``, ...) for the rest of
    the process; on this it is an error."""

    __slots__ = ("fn",)

    def __init__(self, fn):
        object.__setattr__(self, "fn", fn)

    def __call__(self, *args):
        return self.fn(*args)

    def __setattr__(self, name, value):
        raise TypeError("a pickle tried to set an attribute of an allowed function")

    def __setstate__(self, state):
        raise TypeError("a pickle tried to set the state of an allowed function")


_TENSOR, _PARAMETER = _Sealed(_rebuild_tensor), _Sealed(_rebuild_parameter)
ALLOWED = types.MappingProxyType({  # "module.name" -> what the unpickler gets for it
    "torch._utils._rebuild_tensor": _TENSOR,
    "torch._utils._rebuild_tensor_v2": _TENSOR,
    "torch._utils._rebuild_parameter": _PARAMETER,
    "torch._utils._rebuild_parameter_with_state": _PARAMETER,
    "torch._tensor._rebuild_from_type_v2": _Sealed(_rebuild_from_type),
    "torch.Tensor": _Marker("torch.Tensor"),
    "torch.nn.parameter.Parameter": _Marker("torch.nn.parameter.Parameter"),
    "torch.Size": tuple,
    "collections.OrderedDict": _OrderedDict,
    "numpy.dtype": _Sealed(numbers.make_dtype),
    "numpy._core.multiarray.scalar": _Sealed(numbers.rebuild_scalar),  # numpy >= 2
    "numpy.core.multiarray.scalar": _Sealed(numbers.rebuild_scalar),  # numpy < 2
    "builtins.set": set,
    "builtins.complex": complex,
    "_codecs.encode": _Sealed(_encode),
    **{f"{module}.{name}": _StorageType(dtype) for name, dtype in STORAGE_DTYPES.items()
       for module in ("torch", "torch.cuda") if name != "UntypedStorage"},
    "torch.UntypedStorage": _StorageType(STORAGE_DTYPES["UntypedStorage"]),
    "torch.storage.UntypedStorage": _StorageType(STORAGE_DTYPES["UntypedStorage"]),
})
_PY2_MODULES = types.MappingProxyType({"__builtin__": "builtins"})  # protocol-2 module names


# --------------------------------------------------------------------------------------------
# The restricted unpickler.
# --------------------------------------------------------------------------------------------


def _clip(text: str, n: int = 60) -> str:
    """``text`` on one line, at most ``n`` characters."""
    text = "".join(c if c.isprintable() else "?" for c in str(text))
    return text if len(text) <= n else text[:n - 3] + "..."


class _Unpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED` globals and the ``'storage'``
    persistent ids (to :class:`_StorageRef`); ``legacy`` selects the 6-field ids."""

    def __init__(self, file, path: str, legacy: bool):
        super().__init__(file, encoding="utf-8")
        self._path, self._legacy = path, legacy

    def find_class(self, module, name):
        module = _PY2_MODULES.get(module, module)
        full = f"{module}.{name}"
        if full not in ALLOWED:
            raise UnsafePickleError(f"{self._path}: refused to unpickle the global "
                                    f"{_clip(full, 80)} (only tensors and plain containers load)")
        return ALLOWED[full]

    def persistent_load(self, pid):
        fields = 6 if self._legacy else 5
        if not (isinstance(pid, tuple) and len(pid) == fields and pid[0] in ("storage", b"storage")
                and isinstance(pid[1], _StorageType) and isinstance(pid[2], str)
                and _ints((pid[4],))):
            raise TypeError(f"unexpected persistent id {_clip(repr(pid), 40)}")
        dtype, key, numel = pid[1].dtype, pid[2], int(pid[4])
        view = pid[5] if self._legacy else None
        if view is None:
            return _StorageRef(key, dtype, numel, 0, numel)
        if not (isinstance(view, tuple) and len(view) == 3 and _ints(view[1:])
                and view[1] + view[2] <= numel):
            raise TypeError(f"bad storage view {_clip(repr(view), 40)}")
        return _StorageRef(key, dtype, numel, int(view[1]), int(view[2]))


def _unpickle(file, path: str, what: str, legacy: bool = False):
    """One pickle from ``file`` by :class:`_Unpickler`; any failure -> :class:`PthError`."""
    try:
        return _Unpickler(file, path, legacy).load()
    except PthError:
        raise
    except Exception as e:  # malformed pickles raise anything from EOFError to RecursionError
        raise PthError(_message(path, f"{what} is not a readable state-dict pickle "
                                      f"({type(e).__name__}: {e})")) from None


def _message(path: str, what: str) -> str:
    return f"{path}: {_clip(what, MAX_WHAT)}"


# --------------------------------------------------------------------------------------------
# Storages and tensors.
# --------------------------------------------------------------------------------------------


def _elements(raw: bytes, dtype: np.dtype, numel: int, byteorder: str) -> np.ndarray:
    """The first ``numel`` elements of ``raw`` (``byteorder``-endian) as a native array of
    ``dtype`` (read-only where no byte swap was needed); ValueError when ``raw`` is short."""
    if len(raw) < numel * dtype.itemsize:
        raise ValueError(f"{len(raw)} bytes, not the {numel * dtype.itemsize} of {numel} "
                         f"{dtype.name} elements")
    unit = dtype.itemsize // 2 if dtype.kind == "c" else dtype.itemsize  # complex: 2 floats
    data = np.frombuffer(raw, np.uint8, numel * dtype.itemsize)
    if unit > 1 and byteorder != ("little" if np.little_endian else "big"):
        order = ">" if byteorder == "big" else "<"
        data = data.view(f"{order}u{unit}").astype(f"=u{unit}").view(np.uint8)
    return data.view(dtype)


def _geometry(t: _Tensor) -> int:
    """The number of elements of tensor ``t`` after checking its geometry where it is used
    (whatever built it): integer, non-negative offset, sizes and strides, its first and last
    elements inside its storage.  TypeError / ValueError otherwise."""
    ref = t.storage
    if not (isinstance(ref, _StorageRef) and isinstance(t.size, tuple)
            and isinstance(t.stride, tuple) and len(t.size) == len(t.stride)
            and _ints(t.size) and _ints(t.stride) and _ints((t.offset,))):
        raise TypeError(f"bad tensor geometry size={_clip(repr(t.size), 30)} "
                        f"stride={_clip(repr(t.stride), 30)} offset={_clip(repr(t.offset), 12)}")
    numel = int(np.prod(t.size, dtype=object)) if t.size else 1
    if numel == 0:
        return 0
    last = t.offset + sum((n - 1) * st for n, st in zip(t.size, t.stride))
    if t.offset >= ref.numel or last >= ref.numel:
        raise ValueError(f"a tensor of size {_clip(repr(t.size), 30)}, stride "
                         f"{_clip(repr(t.stride), 30)} at offset {t.offset} runs past its storage "
                         f"of {ref.numel} elements")
    return numel


def _build(t: _Tensor, storage: np.ndarray) -> np.ndarray:
    """The values of tensor ``t`` (a C-contiguous copy) from the elements of its storage."""
    numel = _geometry(t)
    base = storage[t.storage.offset:t.storage.offset + t.storage.numel]
    if numel == 0:
        return np.zeros(t.size, base.dtype)
    if len(base) < t.storage.numel:
        raise ValueError(f"storage {_clip(t.storage.key, 20)} holds {len(base)} elements, not "
                         f"{t.storage.numel}")
    view = np.lib.stride_tricks.as_strided(
        base[t.offset:], t.size, tuple(st * base.itemsize for st in t.stride), writeable=False)
    return np.array(view, order="C")


def _walk(obj, leaf):
    """``obj`` with every :class:`_Tensor` and :class:`_StorageRef` ``o`` replaced by
    ``leaf(o)``; lists, tuples and dicts (``OrderedDict`` stays one) are rebuilt, and what the
    pickle shared stays shared (each object is visited once)."""
    memo: dict[int, object] = {}

    def walk(o):
        if id(o) in memo:
            return memo[id(o)]
        if isinstance(o, (_Tensor, _StorageRef)):
            out = leaf(o)
        elif isinstance(o, list):
            out = memo[id(o)] = []
            out.extend(walk(v) for v in o)
        elif isinstance(o, dict):  # an _OrderedDict is given back as a plain OrderedDict
            out = memo[id(o)] = (collections.OrderedDict()
                                 if isinstance(o, collections.OrderedDict) else {})
            for k, v in o.items():
                out[k] = walk(v)
        elif isinstance(o, tuple):
            out = tuple(walk(v) for v in o)
        else:
            return o
        memo[id(o)] = out
        return out

    return walk(obj)


def _storages(path: str, obj) -> dict[str, _StorageRef]:
    """{key: a reference to it} of every storage that ``obj`` refers to; a key named with two
    dtypes or sizes is an error."""
    out: dict[str, _StorageRef] = {}

    def note(o):
        ref = o.storage if isinstance(o, _Tensor) else o
        first = out.setdefault(ref.key, ref)
        if (first.dtype, first.total) != (ref.dtype, ref.total):
            raise PthError(_message(path, f"storage {_clip(ref.key, 20)} is referred to as "
                                          f"{first.total} {first.dtype.name} and as {ref.total} "
                                          f"{ref.dtype.name} elements"))
        return o

    _walk(obj, note)
    return out


COPY_FACTOR = 4  # default copy budget: the file's storage bytes times this ...
COPY_FLOOR = 64 * 2**20  # ... and at least this many bytes


def _copy_bytes(o) -> int:
    if isinstance(o, _Tensor):
        return _geometry(o) * o.storage.dtype.itemsize
    return o.numel * o.dtype.itemsize


def _materialize(path: str, obj, fetch, copy_budget: int | None = None):
    """``obj`` with its tensors (and any bare storage, as a 1-D array) built from the
    storages ``fetch(ref)`` reads: once per storage, however many tensors view it.  Every
    tensor's geometry is checked, and the copies together may take at most ``copy_budget``
    bytes (default: :data:`COPY_FACTOR` x the storages' bytes, at least :data:`COPY_FLOOR`), so
    a small storage viewed as a huge broadcast tensor (``expand``) is refused before any memory
    is taken."""
    refs = _storages(path, obj)
    total = 0

    def count(o):
        nonlocal total
        try:
            total += _copy_bytes(o)
        except (TypeError, ValueError) as e:
            raise PthError(_message(path, str(e))) from None
        return o

    _walk(obj, count)
    storage_bytes = sum(r.total * r.dtype.itemsize for r in refs.values())
    budget = (max(COPY_FACTOR * storage_bytes, COPY_FLOOR) if copy_budget is None
              else int(copy_budget))
    if total > budget:
        raise PthError(_message(path, f"its tensors would copy {total:,} bytes out of "
                                      f"{storage_bytes:,} bytes of storage (budget {budget:,}; "
                                      "pth.load(..., copy_budget=N) to allow more)"))
    arrays = {key: fetch(ref) for key, ref in refs.items()}

    def leaf(o):
        if isinstance(o, _Tensor):
            return _build(o, arrays[o.storage.key])
        return arrays[o.key][o.offset:o.offset + o.numel].copy()

    return _walk(obj, leaf)


# --------------------------------------------------------------------------------------------
# The two formats.
# --------------------------------------------------------------------------------------------


def _load_zip(path: str, zf: zipfile.ZipFile, copy_budget: int | None = None):
    names = zf.namelist()
    if not names:
        raise PthError(_message(path, "is an empty zip archive, not a torch.save file"))
    archive = names[0].split("/", 1)[0]
    present = set(names)
    if f"{archive}/constants.pkl" in present or any(n.startswith(f"{archive}/code/")
                                                    for n in names):
        raise PthError(_message(path, "is a TorchScript archive (torch.jit.save); save the "
                                      "model's state_dict() with torch.save instead"))
    if f"{archive}/data.pkl" not in present:
        raise PthError(_message(path, f"is a zip archive without {_clip(archive, 30)}/data.pkl, "
                                      "not a torch.save file"))
    byteorder = "little"
    if f"{archive}/byteorder" in present:
        byteorder = zf.read(f"{archive}/byteorder").decode("ascii", "replace").strip()
        if byteorder not in ("little", "big"):
            raise PthError(_message(path, f"unknown byteorder record {_clip(byteorder, 20)!r}"))
    _stored(path, zf.getinfo(f"{archive}/data.pkl"))
    obj = _unpickle(io.BytesIO(zf.read(f"{archive}/data.pkl")), path, "data.pkl")
    refs = _storages(path, obj)
    for ref in refs.values():  # every record checked before any is read
        name = f"{archive}/data/{ref.key}"
        if name not in present:
            if ref.total == 0:
                continue
            raise PthError(_message(path, f"has no storage record {_clip(name)}"))
        info = zf.getinfo(name)
        _stored(path, info)
        if info.file_size != ref.total * ref.dtype.itemsize:
            raise PthError(_message(path, f"{_clip(name, 40)} holds {info.file_size} bytes, not "
                                          f"the {ref.total * ref.dtype.itemsize} of its {ref.total}"
                                          f" {ref.dtype.name} elements"))

    def fetch(ref: _StorageRef) -> np.ndarray:
        name = f"{archive}/data/{ref.key}"
        if name not in present:
            return np.zeros(0, ref.dtype)
        try:
            return _elements(zf.read(name), ref.dtype, ref.total, byteorder)
        except ValueError as e:
            raise PthError(_message(path, f"{_clip(name, 40)} holds {e}")) from None

    return _materialize(path, obj, fetch, copy_budget)


def _stored(path: str, info: zipfile.ZipInfo) -> None:
    """torch.save stores its records uncompressed: a compressed one (a deflate bomb can inflate
    a few kB to GBs) is refused before it is read."""
    if info.compress_type != zipfile.ZIP_STORED:
        raise PthError(_message(path, f"{_clip(info.filename, 40)} is compressed (method "
                                      f"{info.compress_type}); torch.save stores every record "
                                      "uncompressed"))


def _load_legacy(path: str, f, copy_budget: int | None = None):
    size = os.fstat(f.fileno()).st_size
    if _unpickle(f, path, "the header") != LEGACY_MAGIC:
        raise PthError(_message(path, "is not a PyTorch file (no zip archive, no legacy magic "
                                      "number)"))
    version = _unpickle(f, path, "the header")
    if version != LEGACY_PROTOCOL:
        raise PthError(_message(path, f"has legacy protocol version {_clip(repr(version), 20)}"
                                      f", not {LEGACY_PROTOCOL}"))
    _unpickle(f, path, "the header")  # system facts (the storages are little-endian anyway)
    obj = _unpickle(f, path, "the object", legacy=True)
    keys = _unpickle(f, path, "the storage list")
    refs = _storages(path, obj)
    if not (isinstance(keys, list) and all(isinstance(k, str) for k in keys)
            and sorted(keys) == sorted(refs)):
        raise PthError(_message(path, "has a storage list that does not match the storages "
                                      "its object refers to"))
    raw = {}
    for key in keys:  # one after the other: an int64 element count, then the elements
        ref, head = refs[key], f.read(8)
        count = int.from_bytes(head, "little") if len(head) == 8 else -1
        nbytes = ref.total * ref.dtype.itemsize
        if count != ref.total or f.tell() + nbytes > size:
            raise PthError(_message(path, f"is truncated or corrupt: storage {_clip(key, 20)} "
                                          f"should hold {ref.total} elements"))
        raw[key] = f.read(nbytes)
    return _materialize(path, obj,
                        lambda ref: _elements(raw[ref.key], ref.dtype, ref.total, "little"),
                        copy_budget)


def load(path: str | os.PathLike, copy_budget: int | None = None):
    """The object that ``torch.save`` wrote to ``path``, tensors as NumPy arrays.

    Reads the zip format and the legacy format (see the module docstring) with an unpickler
    that builds only tensors (``nn.Parameter`` included), storages and plain containers
    (dict, ``OrderedDict``, list, tuple, set, str, numbers, bytes, None): no code from the file
    runs.  Each storage is read once however many tensors view it; each tensor becomes a
    C-contiguous copy of its values (offset, size and stride honoured), ``bfloat16`` as
    ``ml_dtypes.bfloat16``, in the machine's byte order.

    Raises:
      OSError when the file cannot be opened; :class:`UnsafePickleError` (a ValueError) naming
      the file and the global when the pickle names anything else; :class:`PthError` (a
      ValueError) naming the file for TorchScript archives, old tar files, truncated or corrupt
      files and files that are not PyTorch files at all.
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        head = f.read(2)
        f.seek(0)
        try:
            if head == b"PK":
                try:
                    zf = zipfile.ZipFile(f)
                except zipfile.BadZipFile as e:
                    raise PthError(_message(path, f"is a truncated or corrupt zip archive ({e})")
                                   ) from None
                with zf:
                    return _load_zip(path, zf, copy_budget)
            if head[:1] == b"\x80":  # a binary pickle: the legacy format
                return _load_legacy(path, f, copy_budget)
        except PthError:
            raise
        except MemoryError:
            raise PthError(_message(path, "needs more memory than this machine has")) from None
        except Exception as e:  # anything a crafted file provokes is one PthError naming it
            raise PthError(_message(path, f"is corrupt ({type(e).__name__}: {e})")) from None
    if _is_tar(path):
        raise PthError(_message(path, "is in PyTorch's old tar format; re-save a trusted copy "
                                      "with torch.save(torch.load(f, weights_only=False), f2)"))
    raise PthError(_message(path, "is not a PyTorch file (neither torch.save's zip format nor "
                                  "its legacy one)"))


def _is_tar(path: str) -> bool:
    try:
        return tarfile.is_tarfile(path)
    except (OSError, tarfile.TarError, EOFError):
        return False

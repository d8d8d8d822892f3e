"""The official ZebraPose code table (``Class_CorresPointXXXXXX.txt``) as a surface encoding, so
converted official networks predict poses with the codes they were trained on."""

from __future__ import annotations

import os
import warnings

import numpy as np

from zebrajax.surface import encoding as encoding_lib


def read_official_codes(path: str | os.PathLike):
    """A :class:`zebrajax.surface.encoding.SurfaceEncoding` from the official lookup table
    ``Class_CorresPointXXXXXX.txt`` (header ``classes radix bits``, then ``id x y z`` mm lines;
    the official ``generate_gt`` output).

    The encoding holds the table only (no mesh: ``vertices``/``faces`` are empty), enough for
    the predictor.  ``centers_bits`` is the table; a class without a 3D point (``nan`` in the
    file: a class with no face) takes the point of its shortest-coarser prefix that has one,
    instead of the official model origin.  ``centers_j`` (fewer bits, ``ignore_bits``) is the
    unweighted mean of its leaves' points, as the official ``--ignore_bit`` tables, skipping
    NaN leaves.
    """
    path = os.fspath(path)
    try:
        with open(path) as f:
            lines = [ln.split() for ln in f if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the official code table ({e})") from e
    try:
        total, radix, bits = (int(x) for x in lines[0][:3])
        rows = [(int(float(p[0])), float(p[1]), float(p[2]), float(p[3])) for p in lines[1:]]
    except (IndexError, ValueError) as e:
        raise ValueError(f"{path}: not an official Class_CorresPoint table: expected a "
                         "'classes radix bits' header and 'id x y z' lines") from e
    if radix != 2 or total != 2**bits:
        raise ValueError(f"{path}: header says {total} classes, radix {radix}, {bits} bits; "
                         "expected radix 2 and 2**bits classes")
    leaves = np.full((total, 3), np.nan)
    for cid, x, y, z in rows:
        if not 0 <= cid < total:
            raise ValueError(f"{path}: class id {cid} outside [0, {total})")
        leaves[cid] = (x, y, z)
    centers = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of an all-NaN group
        for j in range(1, bits + 1):
            centers.append(np.nanmean(leaves.reshape(2**j, -1, 3), axis=1))
    if np.isnan(centers[0]).any():
        raise ValueError(f"{path}: a first-level half of the codes has no 3D point at all")
    for j in range(1, bits):  # fill empty prefixes from their parent, top-down
        parent = np.repeat(centers[j - 1], 2, axis=0)
        centers[j] = np.where(np.isnan(centers[j]), parent, centers[j])
    return encoding_lib.SurfaceEncoding(
        vertices=np.zeros((0, 3), np.float32), faces=np.zeros((0, 3), np.int32),
        vertex_codes=np.zeros((0,), np.uint32), face_codes=np.zeros((0,), np.uint32),
        centers=tuple(c.astype(np.float32) for c in centers), bits=bits, seed=-1,
        source=os.path.abspath(path))


def read_codes(path: str | os.PathLike):
    """The surface encoding in ``path``: a zebrajax ``.npz`` or an official ``.txt`` table."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: codes file not found")
    if path.lower().endswith(".txt"):
        return read_official_codes(path)
    return encoding_lib.load(path)

"""Instance records: every training instance's neighbourhood decoded once, read by memory map.

A :class:`zebrajax.data.pipeline.BopSource` sample decodes a full JPEG or PNG image, two mask
PNGs and a 24-bit code-map PNG every time it is read (about 10 ms of the 19 ms a paper-size
sample costs).  :func:`build` decodes each instance once and stores the part of the image that
any training crop of it can read (the *window*, see :func:`window`), at the image's own
resolution, in three flat memory-mapped arrays; :class:`RecordSource` reads a sample back by
copying its slices of those arrays, with no decoding.  Its elements are the raw sample restricted
to the window, plus ``origin`` (the window's top-left pixel in the full image) and ``image_size``
(the full image's (W, H)), which :func:`zebrajax.data.transforms.crop_sample` and
:func:`zebrajax.data.augment.color_augment` use to give the same crops, labels and colour
augmentation as on the full image (see those functions for what is exact and what is equal in
distribution).

Store layout (one folder per split, object and crop setting, ``{labels_dir}_records/``
``obj_{id:06d}_{fingerprint[:16]}/``):

- ``meta.json``: format version, fingerprint, sample count, ``done`` (instances written so
  far), code dtype;
- ``windows.npy``: (n, 7) int64 rows ``x0, y0, w, h, pixel offset, image W, image H``;
- ``rgb.u8`` (3 bytes per pixel), ``masks.u8`` (1 byte: bit 0 visible mask, bit 1 full mask,
  bit 2 "has a code"), ``codes.bin`` (the code, uint8 / uint16 / uint32 by the code length: 4
  to 7 bytes per pixel in all).

The fingerprint hashes the index (ids, boxes), every source file's size and modification time,
the crop settings that size the windows, and the format version: labels rendered again, another
encoding, or other zoom settings give another folder, never a stale read.  Building is
resumable: instances are appended in order, and ``done`` and the pixel count are advanced
(atomically, after an fsync) every few hundred instances; a killed build cuts the files back to
the last advance and goes on from there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os

import numpy as np
from tqdm import tqdm

from zebrajax import storage
from zebrajax.data import pipeline
from zebrajax.formats import bop

FORMAT_VERSION = 1
# Pixels beyond the largest crop that the window keeps: 1 for the bilinear sample, 4 for the
# colour augmentation's blurs (motion blur 5 px and Gaussian blur 5 px in a row), 1 for rounding.
MARGIN = 6
_ROW = ("x0", "y0", "w", "h", "offset", "image_w", "image_h")
_META = "meta.json"
_FLUSH_EVERY = 256


@dataclasses.dataclass(frozen=True)
class Reach:
    """How far a training crop of a box can reach: ``scale`` is the largest size factor (zoom-in
    scale times padding), ``shift`` the largest centre shift as a fraction of the box's width and
    height (:func:`zebrajax.data.crops.zoom_in_box`)."""

    scale: float
    shift: float

    @classmethod
    def from_config(cls, cfg) -> "Reach":
        hi = max(float(cfg.zoom_scale[1]), 1.0) if cfg.zoom_in else 1.0
        shift = float(cfg.zoom_shift) if cfg.zoom_in else 0.0
        return cls(scale=hi * float(cfg.padding), shift=shift)


def window(bbox_xywh, image_wh: tuple[int, int], reach: Reach, margin: int = MARGIN
           ) -> tuple[int, int, int, int]:
    """The pixels any training crop of a box reads: ``(x0, y0, w, h)``, clipped to the image.

    A zoomed crop is centred within ``shift`` box widths / heights of the box centre and its
    square window (``crop_square_resize``; ``crop_resize``'s window lies inside it) has side at
    most ``scale * max(w, h)``; the window adds ``margin`` pixels around the union of those.
    """
    x, y, bw, bh = (float(v) for v in np.asarray(bbox_xywh, np.float64).reshape(4))
    bw, bh = max(bw, 1.0), max(bh, 1.0)
    cx, cy = x + 0.5 * bw, y + 0.5 * bh
    half = 0.5 * reach.scale * max(bw, bh)
    ex, ey = reach.shift * bw + half + margin, reach.shift * bh + half + margin
    W, H = (int(v) for v in image_wh)
    x0, y0 = max(int(math.floor(cx - ex)), 0), max(int(math.floor(cy - ey)), 0)
    x1, y1 = min(int(math.ceil(cx + ex)) + 1, W), min(int(math.ceil(cy + ey)) + 1, H)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"box {list(np.asarray(bbox_xywh).reshape(4))} lies outside the {W}x{H} "
                         f"image")
    return x0, y0, x1 - x0, y1 - y0


def _code_dtype(code_bits: int) -> np.dtype:
    if code_bits <= 8:
        return np.dtype(np.uint8)
    if code_bits <= 16:
        return np.dtype(np.uint16)
    return np.dtype(np.uint32)


def _files(index: pipeline.SampleIndex, i: int) -> list[str]:
    sdir = bop.scene_dir(index.root, index.split, int(index.scene_id[i]))
    im, gt = int(index.im_id[i]), int(index.gt_id[i])
    modality = "rgb" if os.path.isdir(os.path.join(sdir, "rgb")) else "gray"
    return [bop.image_path(sdir, im, modality), bop.mask_path(sdir, im, gt, True),
            bop.mask_path(sdir, im, gt, False),
            pipeline.code_map_path(index.codes_dir, int(index.scene_id[i]), im, gt)]


def fingerprint(index: pipeline.SampleIndex, reach: Reach, code_bits: int) -> str:
    """A hex digest of everything a store's contents depend on (see the module doc)."""
    h = hashlib.sha256()
    h.update(json.dumps({"version": FORMAT_VERSION, "margin": MARGIN, "scale": reach.scale,
                         "shift": reach.shift, "code_bits": int(code_bits),
                         "root": os.path.abspath(index.root), "split": index.split,
                         "codes_dir": os.path.abspath(index.codes_dir), "obj": index.obj_id,
                         "min_visib": index.min_visib_fract}, sort_keys=True).encode())
    for a in (index.scene_id, index.im_id, index.gt_id, index.bbox_visib):
        h.update(np.ascontiguousarray(a).tobytes())
    for i in range(len(index)):
        for path in _files(index, i):
            try:
                st = os.stat(path)
            except FileNotFoundError:
                raise FileNotFoundError(
                    f"instance records: source file not found: {path}") from None
            h.update(f"{path}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def store_dir(index: pipeline.SampleIndex, digest: str) -> str:
    return os.path.join(index.codes_dir.rstrip(os.sep) + "_records",
                        f"obj_{index.obj_id:06d}_{digest[:16]}")


def build(index: pipeline.SampleIndex, reach: Reach, code_bits: int, progress: bool = True
          ) -> str:
    """Build (or finish, or find) the record store of one index; returns its folder.

    Args:
      index: the samples (one object, one split), as for :class:`BopSource`.
      reach: the crop settings' reach (:meth:`Reach.from_config`).
      code_bits: the code length (sizes the stored code dtype; a larger code is an error naming
        the code-map file).
      progress: a tqdm bar over the instances.
    """
    source = pipeline.BopSource(index)  # checks the code-map folder
    digest = fingerprint(index, reach, code_bits)
    out = store_dir(index, digest)
    meta_path = os.path.join(out, _META)
    n = len(index)
    if os.path.isfile(meta_path):
        with open(meta_path) as f:
            meta = json.load(f)
        if meta.get("fingerprint") != digest or meta.get("n") != n:
            raise ValueError(f"{meta_path}: holds another store (fingerprint or size differ); "
                             f"delete {out}")
        if meta["done"] == n:
            return out
    with storage.folder_lock(out, f"records {index.split} obj {index.obj_id}"):
        return _build(index, source, reach, out, meta_path, n, code_bits, digest, progress)


def _build(index, source, reach, out, meta_path, n, code_bits, digest, progress) -> str:
    """The body of :func:`build`, under the store's lock."""
    code_dtype = _code_dtype(code_bits)
    names = ("rgb.u8", "masks.u8", "codes.bin")
    bytes_per_px = (3, 1, code_dtype.itemsize)
    meta = None
    if os.path.isfile(meta_path):  # read again under the lock: another build may have ended
        with open(meta_path) as f:
            meta = json.load(f)
        if meta["done"] == n:
            return out
    else:
        os.makedirs(out, exist_ok=True)
        np.lib.format.open_memmap(os.path.join(out, "windows.npy"), "w+", np.int64,
                                  (n, len(_ROW))).flush()
        for name in names:
            open(os.path.join(out, name), "wb").close()
        meta = {"version": FORMAT_VERSION, "fingerprint": digest, "n": n, "done": 0,
                "pixels": 0, "code_dtype": code_dtype.name, "root": index.root,
                "split": index.split, "obj_id": index.obj_id}
        storage.write_json(meta_path, meta)
    rows = np.load(os.path.join(out, "windows.npy"), mmap_mode="r+")
    pixels = int(meta["pixels"])
    files = []
    # drop what a killed build wrote after its last advance
    for name, b in zip(names, bytes_per_px):
        f = open(os.path.join(out, name), "r+b")
        f.truncate(pixels * b)
        f.seek(pixels * b)
        files.append(f)
    top = 2 ** int(code_bits) - 1
    start = saved = int(meta["done"])  # saved: the instances meta.json on disk counts
    bar = tqdm(total=n, initial=start, desc=f"records {index.split} obj {index.obj_id}",
               unit="inst", disable=not progress)
    try:
        for i in range(start, n):
            e = source[i]
            H, W = e["image"].shape[:2]
            x0, y0, w, h = window(index.bbox_visib[i], (W, H), reach)
            sl = np.s_[y0:y0 + h, x0:x0 + w]
            c = e["code_map"][sl]
            if c.max(initial=0) > top:
                raise ValueError(f"{_files(index, i)[3]}: code {int(c.max())} does not fit "
                                 f"{code_bits} bits (the records' code_bits)")
            has_code = c >= 0
            m = (e["mask_visib"][sl].astype(np.uint8) | (e["mask"][sl].astype(np.uint8) << 1)
                 | (has_code.astype(np.uint8) << 2))
            c = np.where(has_code, c, 0)
            files[0].write(np.ascontiguousarray(e["image"][sl]).tobytes())
            files[1].write(np.ascontiguousarray(m).tobytes())
            files[2].write(c.astype(code_dtype).tobytes())
            rows[i] = (x0, y0, w, h, pixels, W, H)
            pixels += w * h
            bar.update(1)
            if (i + 1) % _FLUSH_EVERY == 0 or i + 1 == n:
                for f in files:
                    f.flush()
                    os.fsync(f.fileno())
                rows.flush()
                meta.update(done=i + 1, pixels=pixels)
                storage.write_json(meta_path, meta)
                saved = i + 1
    except OSError as e:
        if not storage.is_disk_full(e):  # also meta.json's own DiskFull: say what the store needs
            raise
        per = sum(bytes_per_px) * pixels / max(i, 1)  # bytes per instance so far
        raise storage.DiskFull(out, int(per * (n - saved)) or None,
                               f"the records of {n - saved} more instances") from e
    finally:
        for f in files:
            f.close()
        bar.close()
    return out


class RecordSource:
    """Grain random-access source over a record store (see the module doc): element i is
    :class:`BopSource`'s element i cut to the instance's window, plus ``origin`` (2,) int32
    (x0, y0) and ``image_size`` (2,) int32 (W, H).  The arrays are copied out of the memory maps
    (nothing is decoded); picklable (the maps open lazily in each process)."""

    def __init__(self, index: pipeline.SampleIndex, folder: str):
        meta_path = os.path.join(folder, _META)
        if not os.path.isfile(meta_path):
            raise FileNotFoundError(f"instance records not found: {meta_path} (build them with "
                                    f"zebrajax.data.records.build)")
        with open(meta_path) as f:
            meta = json.load(f)
        if meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{meta_path}: format version {meta.get('version')}, this zebrajax "
                             f"reads {FORMAT_VERSION}; delete {folder} to rebuild")
        if meta["done"] != meta["n"] or meta["n"] != len(index):
            raise ValueError(f"{meta_path}: {meta['done']} of {meta['n']} instances written "
                             f"(the index has {len(index)}); finish it with records.build")
        self.index = index
        self.folder = folder
        self._meta = meta
        self._maps = None

    def __len__(self) -> int:
        return len(self.index)

    def __repr__(self) -> str:
        return f"RecordSource({self.folder}, n={len(self)})"

    def __getstate__(self):
        return {"index": self.index, "folder": self.folder, "_meta": self._meta}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._maps = None

    def _open(self):
        if self._maps is None:
            f, px = self.folder, max(int(self._meta["pixels"]), 1)
            self._maps = (np.load(os.path.join(f, "windows.npy")),
                          np.memmap(os.path.join(f, "rgb.u8"), np.uint8, "r", shape=(3 * px,)),
                          np.memmap(os.path.join(f, "masks.u8"), np.uint8, "r", shape=(px,)),
                          np.memmap(os.path.join(f, "codes.bin"),
                                    np.dtype(self._meta["code_dtype"]), "r", shape=(px,)))
        return self._maps

    def __getitem__(self, i) -> dict:
        i = pipeline._source_index(self, i)
        rows, rgb, masks, codes = self._open()
        x0, y0, w, h, off, W, H = (int(v) for v in rows[i])
        m = np.asarray(masks[off:off + w * h]).reshape(h, w)
        ix = self.index
        return {
            "image": np.array(rgb[3 * off:3 * (off + w * h)]).reshape(h, w, 3),
            "mask_visib": (m & 1).astype(bool), "mask": (m & 2).astype(bool),
            "code_map": np.where(m & 4, np.asarray(codes[off:off + w * h]).reshape(h, w)
                                 .astype(np.int32), np.int32(-1)),
            "origin": np.array([x0, y0], np.int32), "image_size": np.array([W, H], np.int32),
            "K": ix.K[i].copy(), "R": ix.R[i].copy(), "t": ix.t[i].copy(),
            "bbox_visib": ix.bbox_visib[i].copy(), "obj_id": ix.obj_id,
            "scene_id": int(ix.scene_id[i]), "im_id": int(ix.im_id[i]),
            "gt_id": int(ix.gt_id[i]), "index": i}


def source(index: pipeline.SampleIndex, reach: Reach, code_bits: int, progress: bool = True
           ) -> RecordSource:
    """:func:`build` (or find) the store of ``index`` and open it."""
    return RecordSource(index, build(index, reach, code_bits, progress))

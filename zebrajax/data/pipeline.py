"""Grain input pipelines over BOP splits with prerendered code maps.

Pieces, in the order data flows:

1. :func:`index_split` -> :class:`SampleIndex`: every (image, GT instance) of one object in a
   split with ``visib_fract > min_visib_fract`` (strict, as the official loader).
2. :class:`BopSource`: grain ``RandomAccessDataSource`` over an index; element = the raw sample
   (full image, masks, code map, pose, K, bbox_visib).
   :class:`ObjectsSource` joins the sources of several objects (balanced or proportional), for
   a multi-object network's mixed-object batches.
3. :func:`make_train_dataset`: a ``MapDataset`` whose element k is training batch k, mixing
   several sources in a fixed number of rows per batch (e.g. 8 real + 24 pbr, the paper's LM-O
   batch), with :class:`zebrajax.data.transforms.TrainTransform` applied to every row.  Infinite,
   and batch k is a pure function of (seed, k): see :class:`MixedBatchSampler` for the exact
   rule.
4. :func:`make_train_iterator`: ``to_iter_dataset`` + optional ``mp_prefetch`` workers; its state is
   JSON-serialisable and restores to exactly the next batch.
5. :func:`make_eval_dataset`: one element per sample, in index order, no shuffling.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
from typing import Sequence

import grain
import numpy as np

from zebrajax import config
from zebrajax.data.transforms import EvalTransform, TrainTransform
from zebrajax.formats import bop, codemap

# The number of batches of a training dataset: "infinite" (k never wraps in practice), and small
# enough that k * batch_size stays far inside int64.
TRAIN_LENGTH = 2**48

# --------------------------------------------------------------------------------------------
# Sample index.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class SampleIndex:
    """The samples of one object in one split (n rows; all poses model -> camera, mm).

    Attributes:
      root, split: the BOP dataset folder and split name.
      codes_dir: the split's code maps, ``{codes_dir}/{scene:06d}/{im:06d}_{gt:06d}.png``.
      obj_id: the object.
      min_visib_fract: the (strict) visibility threshold used.
      scene_id, im_id, gt_id: (n,) int32.
      R: (n, 3, 3) float64.  t: (n, 3) float64 mm.  K: (n, 3, 3) float64 (per-image cam_K).
      bbox_visib: (n, 4) float64 [x, y, w, h] px.  visib_fract: (n,) float64.
    """

    root: str
    split: str
    codes_dir: str
    obj_id: int
    min_visib_fract: float
    scene_id: np.ndarray
    im_id: np.ndarray
    gt_id: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    bbox_visib: np.ndarray
    visib_fract: np.ndarray

    def __len__(self) -> int:
        return int(self.scene_id.shape[0])


def index_split(dataset_root: str | os.PathLike, split: str, obj_id: int, min_visib_fract: float,
                codes_dir: str | os.PathLike | None = None) -> SampleIndex:
    """Index every (image, GT instance) of ``obj_id`` in ``split`` with visib_fract > threshold.

    Reads each scene's ``scene_gt.json``, ``scene_gt_info.json`` and ``scene_camera.json``; a
    missing or malformed file, or files that disagree (an image or instance missing from one), is an
    error naming the file.

    Args:
      dataset_root: BOP dataset folder (holding ``{split}/``).
      split: e.g. "train_pbr", "train_real", "test".
      obj_id: the object id.
      min_visib_fract: strict threshold (0.2 for training, 0.1 for test in the reference).
      codes_dir: code-map folder; default ``{root}/{split}_codes``.

    Returns:
      :class:`SampleIndex`, rows ordered by (scene_id, im_id, gt_id).

    Raises:
      ValueError: no sample passes (names split, obj_id and threshold), or inconsistent files.
    """
    root = os.fspath(dataset_root)
    if codes_dir is None:
        codes_dir = os.path.join(root, f"{split}_codes")
    codes_dir = os.fspath(codes_dir)
    obj_id = int(obj_id)
    keys = ("scene_id", "im_id", "gt_id", "R", "t", "K", "bbox_visib", "visib_fract")
    rows = {k: [] for k in keys}
    for scene_id in bop.list_scenes(root, split):
        sdir = bop.scene_dir(root, split, scene_id)
        gt_path = os.path.join(sdir, "scene_gt.json")
        info_path = os.path.join(sdir, "scene_gt_info.json")
        cam_path = os.path.join(sdir, "scene_camera.json")
        gts = bop.load_scene_gt(gt_path)
        infos = bop.load_scene_gt_info(info_path)
        cams = bop.load_scene_camera(cam_path)
        for im_id in sorted(gts):
            insts = gts[im_id]
            if not any(g.obj_id == obj_id for g in insts):
                continue
            if im_id not in infos:
                raise ValueError(f"{info_path}: no entry for image {im_id} (present in {gt_path})")
            if len(infos[im_id]) != len(insts):
                raise ValueError(f"{info_path}: image {im_id} has {len(infos[im_id])} instances, "
                                 f"{gt_path} has {len(insts)}")
            if im_id not in cams:
                raise ValueError(f"{cam_path}: no entry for image {im_id} (present in {gt_path})")
            for gt_id, (g, info) in enumerate(zip(insts, infos[im_id])):
                if g.obj_id != obj_id or not info.visib_fract > min_visib_fract:
                    continue
                rows["scene_id"].append(scene_id)
                rows["im_id"].append(im_id)
                rows["gt_id"].append(gt_id)
                rows["R"].append(g.R)
                rows["t"].append(g.t)
                rows["K"].append(cams[im_id].K)
                rows["bbox_visib"].append(info.bbox_visib)
                rows["visib_fract"].append(info.visib_fract)
    if not rows["scene_id"]:
        raise ValueError(f"no samples in {os.path.join(root, split)} for obj_id {obj_id} with "
                         f"visib_fract > {min_visib_fract}")
    ints = {k: np.asarray(rows[k], np.int32) for k in ("scene_id", "im_id", "gt_id")}
    return SampleIndex(
        root=root, split=split, codes_dir=codes_dir, obj_id=obj_id,
        min_visib_fract=float(min_visib_fract), **ints,
        R=np.asarray(rows["R"], np.float64).reshape(-1, 3, 3),
        t=np.asarray(rows["t"], np.float64).reshape(-1, 3),
        K=np.asarray(rows["K"], np.float64).reshape(-1, 3, 3),
        bbox_visib=np.asarray(rows["bbox_visib"], np.float64).reshape(-1, 4),
        visib_fract=np.asarray(rows["visib_fract"], np.float64))


# --------------------------------------------------------------------------------------------
# Source.
# --------------------------------------------------------------------------------------------


def code_map_path(codes_dir: str, scene_id: int, im_id: int, gt_id: int) -> str:
    """``{codes_dir}/{scene_id:06d}/{im_id:06d}_{gt_id:06d}.png`` (render_labels' layout)."""
    return os.path.join(codes_dir, f"{scene_id:06d}", f"{im_id:06d}_{gt_id:06d}.png")


def _source_index(source, i) -> int:
    """``i`` as an index in [0, len(source)) (negative ones count from the end), or IndexError."""
    n = len(source)
    i = int(i)
    if not -n <= i < n:
        raise IndexError(f"{source!r}: index {i} out of range")
    return i % n


class BopSource:
    """Grain random-access source of raw samples over a :class:`SampleIndex`.

    Stateless after construction (the index is immutable and every read opens its own files), so it
    is thread-safe and picklable; element i depends only on i.

    Element i (a dict):
      image: (H, W, 3) uint8 RGB (gray images stacked to 3 channels).
      mask_visib, mask: (H, W) bool, from ``mask_visib/`` and ``mask/`` (``with_masks``).
      code_map: (H, W) int32, -1 = background (``with_codes``), from ``index.codes_dir``.
      K, R: (3, 3) float64.  t: (3,) float64 mm.  bbox_visib: (4,) float64 [x, y, w, h] px.
      obj_id, scene_id, im_id, gt_id: int.  index: i.

    Args:
      index: the samples.
      with_codes: load code maps (training); False for evaluation data without labels.
      with_masks: load the BOP masks (the shared LM-O test subset, for one, has none).
    """

    def __init__(self, index: SampleIndex, with_codes: bool = True, with_masks: bool = True):
        self.index = index
        self.with_codes = bool(with_codes)
        self.with_masks = bool(with_masks)
        if self.with_codes and not os.path.isdir(index.codes_dir):
            raise FileNotFoundError(
                f"code-map folder not found: {index.codes_dir}; render the labels first with "
                f"`python -m zebrajax.render_labels --dataset-root {index.root} "
                f"--split {index.split}` (or pass with_codes=False for data without labels)")

    def __len__(self) -> int:
        return len(self.index)

    def __repr__(self) -> str:
        ix = self.index
        return (f"BopSource({os.path.join(ix.root, ix.split)}, obj_id={ix.obj_id}, n={len(ix)}, "
                f"with_codes={self.with_codes}, with_masks={self.with_masks})")

    def _image(self, sdir: str, im_id: int) -> np.ndarray:
        modality = "rgb" if os.path.isdir(os.path.join(sdir, "rgb")) else "gray"
        img = bop.load_image(bop.image_path(sdir, im_id, modality))
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        return img

    def __getitem__(self, i) -> dict:
        i = _source_index(self, i)
        ix = self.index
        scene_id, im_id, gt_id = int(ix.scene_id[i]), int(ix.im_id[i]), int(ix.gt_id[i])
        sdir = bop.scene_dir(ix.root, ix.split, scene_id)
        img = self._image(sdir, im_id)
        out = {"image": img}
        if self.with_masks:
            for key, visib in (("mask_visib", True), ("mask", False)):
                m = bop.load_mask(bop.mask_path(sdir, im_id, gt_id, visib))
                if m.shape != img.shape[:2]:
                    raise ValueError(f"{bop.mask_path(sdir, im_id, gt_id, visib)}: mask shape "
                                     f"{m.shape} differs from the image's {img.shape[:2]}")
                out[key] = m
        if self.with_codes:
            path = code_map_path(ix.codes_dir, scene_id, im_id, gt_id)
            if not os.path.isfile(path):
                raise FileNotFoundError(
                    f"code map not found: {path}; render it with `python -m zebrajax.render_labels "
                    f"--dataset-root {ix.root} --split {ix.split}`")
            codes = codemap.read_code_map(path)
            if codes.shape != img.shape[:2]:
                raise ValueError(f"{path}: code map shape {codes.shape} differs from the image's "
                                 f"{img.shape[:2]}")
            out["code_map"] = codes
        out.update(K=ix.K[i].copy(), R=ix.R[i].copy(), t=ix.t[i].copy(),
                   bbox_visib=ix.bbox_visib[i].copy(), obj_id=ix.obj_id, scene_id=scene_id,
                   im_id=im_id, gt_id=gt_id, index=i)
        return out


class CachedSource:
    """A source that keeps the decoded samples of another in memory, up to ``max_mb``.

    Decoding (image, two masks and the code map: PNG/JPEG) is almost all of a sample's cost;
    the quick start's samples decode in 2.8 ms and transform in 0.14 ms, and each is read ~70
    times in a run.  Samples are cached as they are first read, until ``max_mb`` is reached;
    later ones are decoded every time.  Elements are equal to the wrapped source's; their arrays
    are read-only, so a transform that wrote into its input would fail loudly instead of
    corrupting the cache.  Each worker process fills its own cache (a pickled source carries
    none).
    """

    def __init__(self, source, max_mb: float):
        if not max_mb > 0:
            raise ValueError(f"CachedSource needs max_mb > 0, got {max_mb}")
        self.source = source
        self.max_bytes = int(max_mb * 2**20)
        self._cache: dict[int, dict] = {}
        self._bytes = 0

    def __len__(self) -> int:
        return len(self.source)

    def __repr__(self) -> str:
        return f"CachedSource({self.source!r}, max_mb={self.max_bytes / 2**20:g})"

    def __getstate__(self):
        return {"source": self.source, "max_bytes": self.max_bytes}

    def __setstate__(self, state):
        self.source, self.max_bytes = state["source"], state["max_bytes"]
        self._cache, self._bytes = {}, 0

    def __getitem__(self, i) -> dict:
        i = _source_index(self, i)
        hit = self._cache.get(i)
        if hit is not None:
            return dict(hit)
        element = self.source[i]
        for v in element.values():
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
        size = sum(v.nbytes for v in element.values() if isinstance(v, np.ndarray))
        if self._bytes + size <= self.max_bytes:
            self._cache[i] = element
            self._bytes += size
        return dict(element)


class ObjectsSource:
    """The samples of several objects (one source each) as one source, for mixed-object batches.

    ``sampling="proportional"``: the sources one after another (len = sum of theirs), so every
    instance is read once per epoch and an object as often as it appears.
    ``sampling="balanced"``: element i is object k = i mod K, its sample (i div K) mod N_k
    (len = K max_k N_k), so every object is read equally often (a rare object's instances
    repeat within an epoch, a common one's each appear once).  Stateless and picklable; element
    i depends only on i.
    """

    def __init__(self, sources: Sequence, sampling: str = "balanced"):
        if sampling not in config.OBJECT_SAMPLING:
            raise ValueError(f"object sampling must be one of {config.OBJECT_SAMPLING}, got "
                             f"{sampling!r}")
        if not sources:
            raise ValueError("ObjectsSource needs at least one source")
        for s in sources:
            if len(s) == 0:
                raise ValueError(f"{s!r} is empty")
        self.sources = list(sources)
        self.sampling = sampling
        self._sizes = np.array([len(s) for s in self.sources], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(self._sizes)])

    def __len__(self) -> int:
        if self.sampling == "balanced":
            return int(len(self.sources) * self._sizes.max())
        return int(self._starts[-1])

    def __repr__(self) -> str:
        return f"ObjectsSource({self.sources!r}, sampling={self.sampling!r})"

    def locate(self, i) -> tuple[int, int]:
        """(source, index in it) of element i."""
        i = _source_index(self, i)
        if self.sampling == "balanced":
            k = i % len(self.sources)
            return k, int((i // len(self.sources)) % self._sizes[k])
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        return k, int(i - self._starts[k])

    def __getitem__(self, i) -> dict:
        k, j = self.locate(i)
        return self.sources[k][j]


# --------------------------------------------------------------------------------------------
# Training: mixed, infinite, deterministic batches.
# --------------------------------------------------------------------------------------------


def _epoch_seed(seed: int, source: int, epoch: int) -> int:
    """A 32-bit seed for the permutation of one (seed, source, epoch)."""
    return int(np.random.SeedSequence([seed, source, epoch]).generate_state(1, np.uint32)[0])


def source_position(seed: int, source: int, position: int, n: int) -> int:
    """The sample index read at global position ``position`` of a source with ``n`` samples.

    Epoch e = position // n reads a permutation of range(n) that depends only on (seed, source, e)
    (grain's ``index_shuffle``, O(1) per call), at position % n.
    """
    epoch, r = divmod(int(position), n)
    if n == 1:
        return 0
    return int(grain.experimental.index_shuffle(r, max_index=n - 1,
                                                seed=_epoch_seed(seed, source, epoch), rounds=4))


class MixedBatchSampler(grain.transforms.Map):
    """Batch number k -> batch k (a dict of stacked arrays).

    Rows: the first ``batch_sizes[0]`` from source 0, the next ``batch_sizes[1]`` from source 1,
    and so on.  Row i of the share n_s of source s (N_s samples) reads global position
    p = k * n_s + i of that source, i.e. sample :func:`source_position` (seed, s, p, N_s): every
    sample once per epoch e = p // N_s, in a per-(seed, s, e) order.  The augmentation rng of
    batch row r (0 <= r < sum(batch_sizes)) is ``np.random.default_rng([seed, k, r])``.  So batch
    k is a pure function of (seed, k), whatever reads it and in whatever order.
    """

    def __init__(self, sources: Sequence, batch_sizes: Sequence[int], transform: TrainTransform,
                 seed: int):
        if len(sources) != len(batch_sizes) or not sources:
            raise ValueError(f"need one batch size per source, got {len(sources)} sources and "
                             f"batch_sizes={list(batch_sizes)}")
        if any(int(b) != b or b < 0 for b in batch_sizes) or sum(batch_sizes) <= 0:
            raise ValueError(f"batch_sizes must be non-negative integers with a positive sum, got "
                             f"{list(batch_sizes)}")
        for s, (src, b) in enumerate(zip(sources, batch_sizes)):
            if b and len(src) == 0:
                raise ValueError(f"source {s} ({src!r}) is empty")
        if int(seed) != seed or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.sources = list(sources)
        self.batch_sizes = [int(b) for b in batch_sizes]
        self.transform = transform
        self.seed = int(seed)

    def rows(self, k: int) -> list[tuple[int, int]]:
        """(source, sample index) of each row of batch k."""
        out = []
        for s, (src, n_s) in enumerate(zip(self.sources, self.batch_sizes)):
            for i in range(n_s):
                out.append((s, source_position(self.seed, s, k * n_s + i, len(src))))
        return out

    def map(self, k) -> dict:
        k = int(k)
        samples = []
        for r, (s, idx) in enumerate(self.rows(k)):
            rng = np.random.default_rng([self.seed, k, r])
            samples.append(self.transform.random_map(self.sources[s][idx], rng))
        keys = samples[0].keys()
        for r, smp in enumerate(samples):
            if smp.keys() != keys:
                raise ValueError(f"batch {k} row {r} has keys {sorted(smp)}, row 0 has "
                                 f"{sorted(keys)}: sources must give the same fields")
        return {key: np.stack([smp[key] for smp in samples]) for key in keys}


def make_train_dataset(sources: list[BopSource], batch_sizes: list[int],
                       transform: TrainTransform, seed: int) -> grain.MapDataset:
    """An infinite training dataset: element k is batch k (see :class:`MixedBatchSampler`).

    Args:
      sources: one :class:`BopSource` per split (e.g. [real, pbr]).
      batch_sizes: rows per batch from each source (e.g. [8, 24]); the batch has their sum.
      transform: applied to every row with the row's own rng.
      seed: non-negative int.

    Returns:
      ``grain.MapDataset`` of length :data:`TRAIN_LENGTH`; element k: dict of (B, ...) arrays
      (keys of :func:`zebrajax.data.transforms.crop_sample`).
    """
    sampler = MixedBatchSampler(sources, batch_sizes, transform, seed)
    return grain.MapDataset.range(TRAIN_LENGTH).map(sampler)


def _exit_with_parent(worker_index: int, worker_count: int, parent: int) -> None:
    """A loader worker's init: exit once the process that started it is gone.

    grain stops its workers when the iterator closes, but a training process killed by SIGKILL
    or the OOM killer never closes it, and its workers would go on building batches for nobody
    (re-parented to init, each spinning on a core).  A daemon thread polls the parent pid once a
    second; on a change the worker ends with ``os._exit`` (no cleanup: nothing it holds is
    worth saving, batches are rebuilt on resume).  ``parent`` is the training process's pid,
    bound where the iterator is made: a worker that starts after its parent died (a slow start
    on a loaded machine) sees another parent at once and exits.
    """
    del worker_index, worker_count

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="zebrajax-exit-with-parent", daemon=True).start()


def make_train_iterator(dataset: grain.MapDataset, num_workers: int = 0, prefetch: int = 2,
                        num_threads: int | None = None) -> grain.DatasetIterator:
    """Iterate a training dataset, with ``num_workers`` worker processes (0 = in-process).

    Each batch is built by one thread (``num_threads``, default ``prefetch``, batches are built
    concurrently, ``prefetch`` buffered); with workers, worker w builds batches w, w + W, ... and
    the iterator interleaves them back in order, so the batches equal those of 0 workers.

    ``get_state()`` is a JSON-serialisable dict; ``set_state(state)`` on a fresh iterator of the
    same dataset continues with the batch after the last one returned.  Workers exit within
    about a second of the training process's death, however it died (:func:`_exit_with_parent`).
    """
    if num_workers < 0 or prefetch < 1:
        raise ValueError(f"need num_workers >= 0 and prefetch >= 1, got {num_workers}, {prefetch}")
    threads = prefetch if num_threads is None else int(num_threads)
    ds = dataset.to_iter_dataset(grain.ReadOptions(num_threads=threads,
                                                   prefetch_buffer_size=max(prefetch, threads)))
    if num_workers > 0:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers,
                                                         per_worker_buffer_size=prefetch),
                            worker_init_fn=functools.partial(_exit_with_parent,
                                                             parent=os.getpid()))
    return iter(ds)


# --------------------------------------------------------------------------------------------
# Evaluation.
# --------------------------------------------------------------------------------------------


def make_eval_dataset(source: BopSource, transform: EvalTransform) -> grain.MapDataset:
    """One transformed element per sample, in index order (no shuffling, no repetition)."""
    return grain.MapDataset.source(source).map(transform)

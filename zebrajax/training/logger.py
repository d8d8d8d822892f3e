"""The metrics writer of a training run: ``metrics.jsonl`` and TensorBoard (``tb/``).

Only process 0 of a multi-host job writes (:func:`create`); the others get a writer that does
nothing, so the loop calls it unconditionally.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
from tensorboardX import SummaryWriter

from zebrajax import storage

VAL_KEYS = ("add_s_recall", "auc_add_s_or_add", "auc_add_s", "instances", "failed")


def drop_partial_line(path: str) -> None:
    """Cut a text file after its last newline (nothing to do for a missing or complete file)."""
    if not os.path.isfile(path):
        return
    with open(path, "rb+") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            f.truncate(data.rfind(b"\n") + 1)


def _json_value(v: np.ndarray):
    """A metric as JSON: a float, or nested lists with NaN (an object not seen yet) as null."""
    if v.ndim == 0:
        return float(v)
    return [_json_value(x) if np.ndim(x) else (None if np.isnan(x) else float(x)) for x in v]


class MetricsWriter:
    """metrics.jsonl (one JSON row per log step) + TensorBoard (loss terms, per-bit histogram,
    per-bit weights, validation scores).  A multi-object network (``objects``: its obj ids)
    logs the per-bit vectors as one row per object, under ``{name}/obj_{id:06d}/`` in
    TensorBoard; NaN (an object not in the batch, or not seen yet) is null in JSON and left
    out of TensorBoard."""

    def __init__(self, workdir: str, objects=None):
        self.objects = None if objects is None else [int(o) for o in objects]
        path = os.path.join(workdir, "metrics.jsonl")
        drop_partial_line(path)  # a run killed mid-write leaves half a row
        self.jsonl = open(path, "a")
        self.tb = SummaryWriter(os.path.join(workdir, "tb"))

    def write(self, step: int, metrics: dict, steps_per_s: float) -> None:
        row = {"step": step, "steps_per_s": steps_per_s}
        for k, v in metrics.items():
            v = np.asarray(v)
            row[k] = _json_value(v)
            if v.ndim == 0:
                self.tb.add_scalar(f"train/{k}", float(v), step)
        if self.objects is None:
            self._per_bit(metrics, step, "", lambda a: a)
        else:
            for k, o in enumerate(self.objects):
                self._per_bit(metrics, step, f"/obj_{o:06d}", lambda a, k=k: a[k])
        self._row(row)
        with storage.disk_full_guard(os.path.dirname(self.jsonl.name), None, "TensorBoard"):
            self.tb.flush()  # nothing left pending for a close on a full disk

    def _per_bit(self, metrics: dict, step: int, tag: str, pick) -> None:
        for name in ("hist", "bit_error", "weights"):
            vec = pick(np.asarray(metrics[name], np.float64))
            for j, x in enumerate(vec, start=1):
                if np.isfinite(x):
                    self.tb.add_scalar(f"{name}{tag}/digit_{j:02d}", float(x), step)
        vec = pick(np.asarray(metrics["hist"], np.float64))
        if not np.isfinite(vec).all():
            return
        edges = np.arange(1, len(vec) + 1, dtype=np.float64)
        self.tb.add_histogram_raw(  # one bar per bit position: its EMA error rate
            f"hist{tag}/per_bit", min=1.0, max=float(len(vec)), num=int(len(vec)),
            sum=float(np.sum(edges * vec)), sum_squares=float(np.sum(edges**2 * vec)),
            bucket_limits=edges.tolist(), bucket_counts=vec.tolist(), global_step=step)

    def write_validation(self, step: int, summary: dict) -> None:
        for k in VAL_KEYS:
            self.tb.add_scalar(f"val/{k}", float(summary[k]), step)
        self._row({"step": step, "validation": {k: summary[k] for k in VAL_KEYS}})

    def _row(self, row: dict) -> None:
        line = json.dumps(row) + "\n"
        with storage.disk_full_guard(os.path.dirname(self.jsonl.name), len(line),
                                     "a metrics.jsonl row"):
            self.jsonl.write(line)
            self.jsonl.flush()

    def close(self) -> None:
        self.jsonl.close()
        self.tb.close()


class NullWriter:
    """The writer of processes other than 0."""

    def write(self, step: int, metrics: dict, steps_per_s: float) -> None:
        pass

    def write_validation(self, step: int, summary: dict) -> None:
        pass

    def close(self) -> None:
        pass


def create(workdir: str, objects=None):
    """A :class:`MetricsWriter` on process 0 (``objects``: a multi-object network's obj ids), a
    :class:`NullWriter` elsewhere."""
    return MetricsWriter(workdir, objects) if jax.process_index() == 0 else NullWriter()

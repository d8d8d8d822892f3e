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

VAL_KEYS = ("add_s_recall", "auc_add_s_or_add", "auc_add_s", "instances", "failed")


def drop_partial_line(path: str) -> None:
    """Cut a text file after its last newline (nothing to do for a missing or complete file)."""
    if not os.path.isfile(path):
        return
    with open(path, "rb+") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            f.truncate(data.rfind(b"\n") + 1)


class MetricsWriter:
    """metrics.jsonl (one JSON row per log step) + TensorBoard (loss terms, per-bit histogram,
    per-bit weights, validation scores)."""

    def __init__(self, workdir: str):
        path = os.path.join(workdir, "metrics.jsonl")
        drop_partial_line(path)  # a run killed mid-write leaves half a row
        self.jsonl = open(path, "a")
        self.tb = SummaryWriter(os.path.join(workdir, "tb"))

    def write(self, step: int, metrics: dict, steps_per_s: float) -> None:
        row = {"step": step, "steps_per_s": steps_per_s}
        for k, v in metrics.items():
            v = np.asarray(v)
            row[k] = v.tolist() if v.ndim else float(v)
            if v.ndim == 0:
                self.tb.add_scalar(f"train/{k}", float(v), step)
        for name in ("hist", "bit_error", "weights"):
            vec = np.asarray(metrics[name], np.float64)
            for j, x in enumerate(vec, start=1):
                self.tb.add_scalar(f"{name}/digit_{j:02d}", float(x), step)
        vec = np.asarray(metrics["hist"], np.float64)
        edges = np.arange(1, len(vec) + 1, dtype=np.float64)
        self.tb.add_histogram_raw(  # one bar per bit position: its EMA error rate
            "hist/per_bit", min=1.0, max=float(len(vec)), num=int(len(vec)),
            sum=float(np.sum(edges * vec)), sum_squares=float(np.sum(edges**2 * vec)),
            bucket_limits=edges.tolist(), bucket_counts=vec.tolist(), global_step=step)
        self._row(row)

    def write_validation(self, step: int, summary: dict) -> None:
        for k in VAL_KEYS:
            self.tb.add_scalar(f"val/{k}", float(summary[k]), step)
        self._row({"step": step, "validation": {k: summary[k] for k in VAL_KEYS}})

    def _row(self, row: dict) -> None:
        self.jsonl.write(json.dumps(row) + "\n")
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


def create(workdir: str):
    """A :class:`MetricsWriter` on process 0, a :class:`NullWriter` elsewhere."""
    return MetricsWriter(workdir) if jax.process_index() == 0 else NullWriter()

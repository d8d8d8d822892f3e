"""Validation during training, and the best checkpoint it keeps.

With ``val_every`` and ``val_split`` set, the training loop calls the object's
:class:`Validator` every ``val_every`` steps (and at the last step): the current network is
scored on up to ``val_max_images`` images of ``val_split`` (ADD(-S) recall on ground-truth
boxes, :func:`zebrajax.evaluation.scoring.evaluate_object`), and the best one so far (higher
recall; ties go to the higher ADD(-S) AUC) is kept in ``{workdir}/best/`` (its variables, loader
state and config) with ``best.json`` (step, split, scores), which
``zebrajax.predict.load(..., which="best")`` opens.  The official code selected its best model
on the test set; a separate validation split avoids that.

A multi-object network is scored on each of its objects; its summary is the mean over them of
the recall and AUCs (instances and failures summed), with each object's under ``per_object``,
so ``best/`` is chosen by validation over all its objects.
"""

from __future__ import annotations

import json
import os

import jax
import ml_collections
import numpy as np

from zebrajax import storage
from zebrajax.evaluation import scoring
from zebrajax.model import checkpoint, network
from zebrajax.pose import predictor as predictor_lib
from zebrajax.surface import encoding as encoding_lib
from zebrajax.training.logger import VAL_KEYS

BEST_FILE = "best.json"  # {step, split, add_s_recall, ...} of the checkpoint in best/


def better(summary: dict, best: dict | None) -> bool:
    """Higher ADD(-S) recall wins; ties go to the higher ADD(-S) AUC."""
    if best is None:
        return True
    key = lambda d: (d["add_s_recall"], d["auc_add_s_or_add"])  # noqa: E731
    return key(summary) > key(best)


MEAN_KEYS = ("add_s_recall", "auc_add_s_or_add", "auc_add_s")


def combine(summaries: dict) -> dict:
    """One summary of a multi-object network from {obj_id: its summary}: the mean over objects
    of :data:`MEAN_KEYS`, the sums of instances and failures; a single object's unchanged."""
    if len(summaries) == 1:
        return next(iter(summaries.values()))
    out = {k: float(sum(v[k] for v in summaries.values()) / len(summaries)) for k in MEAN_KEYS}
    for k in ("instances", "failed"):
        out[k] = int(sum(v[k] for v in summaries.values()))
    out["per_object"] = {str(o): {k: v[k] for k in VAL_KEYS} for o, v in summaries.items()}
    return out


class Validator:
    """Scores a network of one object, or of several (``obj_id`` a sequence: a multi-object
    network), and keeps the best one in ``{workdir}/best/``."""

    def __init__(self, cfg, workdir: str, obj_id):
        if not cfg.val_split:
            raise ValueError("val_every > 0 needs val_split (a split of dataset_root to score on)")
        split_dir = os.path.join(cfg.dataset_root, cfg.val_split)
        if not os.path.isdir(split_dir):
            raise FileNotFoundError(f"validation split not found: {split_dir} (synthesize it "
                                    "with synthetic.val_images > 0, or set val_every=0)")
        self.obj_ids = ((int(obj_id),) if isinstance(obj_id, (int, np.integer))
                        else tuple(int(o) for o in obj_id))
        self.multi = bool(network.num_heads(cfg))
        self.cfg, self.workdir = cfg, workdir
        self.every, self.last_step = int(cfg.val_every), int(cfg.num_steps)
        self.val_cfg = ml_collections.ConfigDict(cfg.to_dict())
        self.val_cfg.test_split = cfg.val_split
        self.cfg_json = json.loads(cfg.to_json())
        self.best_path = os.path.join(workdir, BEST_FILE)
        self.best = None
        if os.path.isfile(self.best_path):
            with open(self.best_path) as f:
                self.best = json.load(f)
        self._mngr = None
        self._enc = {}

    def due(self, step: int) -> bool:
        return step % self.every == 0 or step == self.last_step

    def score(self, variables) -> dict:
        """The validation summary of network ``variables`` ({"params", "batch_stats"})."""
        summaries = {}
        for o in self.obj_ids:
            if o not in self._enc:  # copied into the workdir by the training loop
                self._enc[o] = encoding_lib.load(
                    checkpoint.encoding_path(self.workdir, o if self.multi else None))
            pred = predictor_lib.from_variables(self.cfg, variables, self._enc[o], o)
            r = scoring.evaluate_object(self.val_cfg, o, self.workdir, pred,
                                        pictures_max=0, progress=False, use_labels=False,
                                        max_images=self.cfg.val_max_images)
            summaries[o] = r["summary"]
        return combine(summaries)

    def __call__(self, step: int, variables, data_state: dict) -> dict:
        """Score the network after ``step`` steps; keep it in best/ if it is the best so far."""
        summary = self.score(variables)
        if better(summary, self.best):
            if self._mngr is None:
                self._mngr = checkpoint.manager(self.workdir, keep=1, subdir=checkpoint.BEST)
            # The checkpoint first, then best.json: best.json never names a missing step.
            checkpoint.save(self._mngr, step, variables, None, data_state, self.cfg_json,
                            wait=True)
            self.best = {"step": step, "split": self.cfg.val_split,
                         **{k: summary[k] for k in VAL_KEYS}}
            if jax.process_index() == 0:
                storage.write_json(self.best_path, self.best)
        return summary

    def describe(self, step: int, summary: dict) -> str:
        return (f"step {step}: validation ADD(-S) {summary['add_s_recall']:.1%} on "
                f"{summary['instances']} instances of {self.cfg.val_split} (best "
                f"{self.best['add_s_recall']:.1%} at step {self.best['step']})")

    def close(self) -> None:
        if self._mngr is not None:
            self._mngr.wait_until_finished()
            self._mngr.close()
            self._mngr = None


def make_validator(cfg, workdir: str, obj_id) -> Validator | None:
    """The network's validator (of one obj id, or of a multi-object network's ids), or None
    when validation is off (``val_every = 0``)."""
    return Validator(cfg, workdir, obj_id) if cfg.val_every else None

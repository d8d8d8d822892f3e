"""Estimates matched to ground truth and localization recall, by the BOP toolkit's rule.

The toolkit (``eval_calc_scores.py``) matches anew for every error type and every threshold of
correctness: per image and object, the estimates in decreasing score order (ties in their given
order), each to the valid, still unmatched ground-truth instance of lowest error *below that
threshold* (``pose_matching.match_poses``); the recall is the number of matched valid instances
over the number of targets (``score.calc_localization_scores``), and AR_MSSD / AR_MSPD are its mean
over the BOP19 thresholds.  With one instance per object and image (LM-O) this is the same as
pairing each estimate with the instance of lowest error once; with repeated objects (T-LESS,
IC-BIN, ITODD, HB, YCB-V) an estimate may match another instance at a tight threshold than at a
loose one, and a once-for-all pairing by another error under-counts.

Errors are normalised before they reach here (MSSD / diameter, MSPD x 640 / image width, ADD(-S)
/ diameter), so one threshold list serves every object.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence


@dataclasses.dataclass(frozen=True)
class ImageObject:
    """One object in one image: its scored ground-truth instances and the estimates of it.

    ``errors[k]`` maps an error type ("mssd", "mspd", "add_s", ...) to {gt_id: normalised error of
    estimate k to that instance}; instances of the object that are not targets may be listed
    there too and are never matched."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_ids: tuple[int, ...]
    scores: tuple[float, ...] = ()
    errors: tuple[Mapping[str, Mapping[int, float]], ...] = ()

    def __post_init__(self):
        if len(self.scores) != len(self.errors):
            raise ValueError(f"scene {self.scene_id} image {self.im_id} obj {self.obj_id}: "
                             f"{len(self.scores)} scores for {len(self.errors)} estimates")


def greedy_match(scores: Sequence[float], errors: Sequence[Mapping[int, float]],
                 threshold: float, valid: Iterable[int]) -> dict[int, int]:
    """{gt_id: estimate index}: the toolkit's ``match_poses`` for one error of one element.

    In decreasing score (a stable sort: equal scores keep their order), each estimate goes to the
    valid, unmatched instance of lowest error strictly below ``threshold`` (on a tie the lowest
    gt id: the toolkit lists an estimate's errors in gt-id order and keeps the first), or to
    none."""
    valid = set(valid)
    order = sorted(range(len(scores)), key=lambda k: scores[k], reverse=True)
    matched: dict[int, int] = {}
    for k in order:
        best, best_err = -1, threshold
        for gt_id, err in sorted(errors[k].items()):
            if gt_id in valid and gt_id not in matched and err < best_err:
                best, best_err = gt_id, err
        if best >= 0:
            matched[best] = k
    return matched


def true_positives(items: Iterable[ImageObject], error: str, threshold: float) -> int:
    """Matched target instances over ``items`` at one threshold of one error type."""
    return sum(len(greedy_match(it.scores, [e[error] for e in it.errors], threshold, it.gt_ids))
               for it in items)


def recall(items: Sequence[ImageObject], error: str, threshold: float,
           n_targets: int | None = None) -> float:
    """True positives over ``n_targets`` (default: the instances listed in ``items``); 0 with no
    targets, as the toolkit's ``calc_recall``."""
    n = sum(len(it.gt_ids) for it in items) if n_targets is None else n_targets
    return true_positives(items, error, threshold) / float(n) if n else 0.0


def average_recall(items: Sequence[ImageObject], error: str, thresholds: Iterable[float],
                   n_targets: int | None = None) -> float:
    """The mean of :func:`recall` over ``thresholds`` (AR_MSSD, AR_MSPD of BOP19)."""
    ths = list(thresholds)
    return float(sum(recall(items, error, t, n_targets) for t in ths) / len(ths))

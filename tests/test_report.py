"""Evaluation outputs: one time per image in the BOP CSV (the toolkit refuses differing times),
recall by visibility."""

import numpy as np

from zebrajax.evaluation import matching, scoring
from zebrajax.formats import results


def test_one_time_per_image_is_the_sum_over_its_objects(tmp_path):
    R, t = np.eye(3), np.array([1.0, 2.0, 3.0])
    rows = [{"scene_id": 2, "im_id": 3, "obj_id": 1, "score": 0.9, "R": R, "t": t, "time": 0.1},
            {"scene_id": 2, "im_id": 3, "obj_id": 5, "score": 0.8, "R": R, "t": t, "time": 0.3},
            {"scene_id": 2, "im_id": 7, "obj_id": 1, "score": 0.7, "R": R, "t": t, "time": 0.2}]
    # obj 8 ran on image 3 too but found nothing: its time still counts for the image
    times = [(2, 3, 0.1), (2, 7, 0.2), (2, 3, 0.3), (2, 3, 0.05)]
    out = scoring.per_image_times(rows, times)
    assert [r["time"] for r in out] == [0.1 + 0.3 + 0.05, 0.1 + 0.3 + 0.05, 0.2]
    path = tmp_path / "x_lmo-test.csv"
    results.write_bop_csv(str(path), out)
    by_image = {}
    for line in path.read_text().splitlines()[1:]:
        scene, im, *_, time = line.split(",")
        by_image.setdefault((scene, im), set()).add(time)
    assert all(len(v) == 1 for v in by_image.values())


def test_recall_by_visib_closed_form():
    rows = [{"visib_fract": 0.2, "add_s": 5.0}, {"visib_fract": 0.25, "add_s": 50.0},
            {"visib_fract": 0.95, "add_s": 9.0}, {"visib_fract": 1.0, "add_s": 10.0},
            {"visib_fract": 0.6, "add_s": 1e4}]
    got = scoring.recall_by_visib(rows, diameter=100.0)  # threshold 10 mm, strict
    assert got == {"0.0-0.3": [0.5, 2], "0.5-0.7": [0.0, 1], "0.9-1.0": [0.5, 2]}


def test_bop19_ar_pools_the_targets_of_all_objects():
    """AR_MSSD as the toolkit computes it: recall per threshold over all targets together (closed
    form; the toolkit itself in tests/test_bop_toolkit.py)."""
    def one(obj, im, mssd, mspd):  # one instance (gt 0) and one estimate, or none (a miss)
        if mssd is None:
            return matching.ImageObject(1, im, obj, (0,))
        return matching.ImageObject(1, im, obj, (0,), (0.5,), ({"mssd": {0: mssd},
                                                                 "mspd": {0: mspd}},))
    a = [one(1, 0, 0.04, 3.0), one(1, 1, 0.32, 12.0), one(1, 2, None, None)]
    b = [one(2, 0, 0.32, 47.0)]
    got = scoring.bop19_ar(a + b)
    # thresholds 0.05..0.5: 0.04 passes all 10, the two 0.32 pass the last 4 (0.35..0.5)
    assert got["ar_mssd"] == np.float64((10 + 4 + 4) / 40)
    # MSPD 5..50 px: 3 passes 10, 12 passes 8 (15..50), 47 passes 1 (50)
    assert got["ar_mspd"] == np.float64((10 + 8 + 1) / 40)
    assert got["targets"] == 4
    per_object_mean = ((10 + 4) / 30 + 4 / 10) / 2  # what a mean over objects would give
    assert abs(got["ar_mssd"] - per_object_mean) > 0.01
    # A targets file with 6 targets (2 of objects not evaluated) divides by 6.
    assert scoring.bop19_ar(a + b, 6)["ar_mssd"] == np.float64((10 + 4 + 4) / 60)


def test_add_s_objects_paper_or_models_info(ycbv_root, tmp_path):
    """YCB-V obj 1 (the master chef can): symmetric in BOP's models_info.json (so symmetry-aware
    labels canonicalise it) but scored with ADD in the paper's list; add_s_objects picks the
    list.  Without models_eval/ the facts fall back to models/, and say so."""
    import json
    import pathlib
    import shutil

    import pytest

    from zebrajax import config

    models = tmp_path / "ycbv" / "models"
    models.mkdir(parents=True)
    for o in (1, 2):
        shutil.copy(ycbv_root / "models" / f"obj_{o:06d}.ply", models)
    entry = {"diameter": 172.0, "min_x": -1.0, "min_y": -1.0, "min_z": -1.0, "size_x": 2.0,
             "size_y": 2.0, "size_z": 2.0}
    (models / "models_info.json").write_text(json.dumps({
        "1": {**entry, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
        "2": entry}))
    exp = str(pathlib.Path(__file__).resolve().parents[1] / "experiments" / "ycbv.py")
    root = f"dataset_root={tmp_path / 'ycbv'}"
    paper = config.load(exp, [root])
    both = config.load(exp, [root, "add_s_objects=models_info"])
    assert paper.add_s_objects == "paper"
    f_paper, f_info = scoring.object_facts(paper, 1), scoring.object_facts(both, 1)
    assert not f_paper.symmetric and f_info.symmetric
    assert len(f_info.syms) == 315 and f_info.eval_models == "models"
    assert not scoring.object_facts(both, 2).symmetric  # no symmetry listed
    with pytest.raises(ValueError, match="add_s_objects"):
        config.load(exp, [root, "add_s_objects=bop"])

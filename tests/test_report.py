"""Evaluation outputs: one time per image in the BOP CSV (the toolkit refuses differing times),
recall by visibility."""

import numpy as np

from zebrajax.evaluation import metrics, scoring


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
    metrics.write_bop_csv(str(path), out)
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

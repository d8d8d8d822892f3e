"""evaluate --targets: BOP'19 target counts, keyframe lists, detection-file images."""

import json
import pathlib
import types

import numpy as np
import pytest

from zebrajax import config
from zebrajax.evaluation import scoring, targets

LMO = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo-6D_Pose-yufu-wang" / "lmo"


def _inst(g_id, visib):
    return (g_id, None, types.SimpleNamespace(visib_fract=visib))


def test_select():
    insts = [_inst(0, 0.05), _inst(1, 0.9), _inst(2, 0.5)]
    assert [g for g, *_ in targets.ALL.select(2, 3, 1, insts, 0.1)] == [1, 2]
    # On the threshold: kept, as the toolkit keeps visib_fract >= visib_gt_min
    # (bop_toolkit_lib.inout.get_im_targets skips only visib_fract < visib_gt_min).
    assert [g for g, *_ in targets.ALL.select(2, 3, 1, [_inst(4, 0.1)], 0.1)] == [4]
    assert targets.ALL.select(2, 3, 1, [_inst(5, float(np.nextafter(0.1, 0)))], 0.1) == []
    counted = targets.Targets("t", counts={(2, 3, 1): 1})
    assert [g for g, *_ in counted.select(2, 3, 1, insts, 0.1)] == [1]  # the most visible
    assert counted.select(2, 4, 1, insts, 0.1) == []
    keyed = targets.Targets("k", images=frozenset({(2, 3)}))
    assert [g for g, *_ in keyed.select(2, 3, 1, insts, 0.1)] == [1, 2]
    assert keyed.select(2, 9, 1, insts, 0.1) == []


def test_file_formats(tmp_path):
    kf = tmp_path / "keyframe.txt"
    kf.write_text("0048/000001\n0048/000002\n\n0059/000010\n")
    assert targets.load(str(kf), "", "test").images == {(48, 1), (48, 2), (59, 10)}
    bop22 = tmp_path / "dets.json"
    bop22.write_text(json.dumps([{"scene_id": 48, "image_id": 1, "category_id": 2, "score": 1.0,
                                  "bbox": [0, 0, 1, 1]}]))
    assert targets.load(str(bop22), "", "test").images == {(48, 1)}
    legacy = tmp_path / "legacy.json"
    legacy.write_text(json.dumps({"48/1": [], "59/10": []}))
    assert targets.load(str(legacy), "", "test").images == {(48, 1), (59, 10)}
    t19 = tmp_path / "t.json"
    t19.write_text(json.dumps([{"scene_id": 2, "im_id": 3, "obj_id": 1, "inst_count": 2}]))
    assert targets.load(str(t19), "", "test").counts == {(2, 3, 1): 2}
    bad = tmp_path / "bad.txt"
    bad.write_text("48-1\n")
    with pytest.raises(ValueError, match="line 1"):
        targets.load(str(bad), "", "test")
    with pytest.raises(FileNotFoundError, match="bop19"):
        targets.load("bop19", str(tmp_path), "test")
    assert targets.load("auto", str(tmp_path), "test") is targets.ALL


@pytest.mark.skipif(not LMO.is_dir(), reason="needs ../shared/data (the real LM-O test images)")
def test_lmo_bop19_targets_count_as_the_file_says():
    with open(LMO / "test_targets_bop19.json") as f:
        expected = {}
        for d in json.load(f):
            expected[d["obj_id"]] = expected.get(d["obj_id"], 0) + d["inst_count"]
    cfg = config.load("experiments/lmo.py", [f"dataset_root={LMO}"])
    chosen = targets.load("auto", str(LMO), "test")
    assert chosen.name == "bop19"
    for obj_id in cfg.objects:
        n = sum(len(w.instances) for w in scoring.test_images(cfg, obj_id, targets=chosen))
        assert n == expected.get(obj_id, 0), obj_id
    assert sum(expected.values()) == 77  # the 10-image subset of the 1,445 LM-O targets
    n_all = sum(len(w.instances) for o in cfg.objects for w in scoring.test_images(cfg, o))
    assert n_all == 79  # visib_fract > 0.1, the old default

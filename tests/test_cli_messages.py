"""Every command's user errors fit on a line (issue 38): bad input to each CLI ends with exit
status != 0, no traceback, and an ``error: ...`` first line of at most 160 characters (each path
in it counted as at most 60) that names the bad thing; detail, if any, on the lines below."""

import json
import pathlib

import pytest

from zebrajax import convert, encode, evaluate, predict, render_labels, sweep, synthesize, train
from tests.test_writers import fits

ROOT = pathlib.Path(__file__).resolve().parents[1]
QS = str(ROOT / "experiments" / "quickstart.py")


def _cases(tmp):
    empty_run = tmp / "empty_run"
    (empty_run / "obj_000001").mkdir(parents=True)
    img_dir = tmp / "imgs"
    img_dir.mkdir()
    (img_dir / "000001.png").write_bytes(b"not a png")
    dets = tmp / "dets.json"
    dets.write_text(json.dumps([{"scene_id": 0, "image_id": 1, "category_id": 1, "score": 1,
                                 "bbox": [1, 1, 5, 5]}]))
    notpth = tmp / "weights.pth"
    notpth.write_bytes(b"garbage")
    return {
        "train: no config file": (train.main, ["experiments/nope.py"], "nope.py"),
        "train: unknown key": (train.main, [QS, "net.bitz=8"], "bitz"),
        "train: bad dtype": (train.main, [QS, "net.dtype=float16"], "float16"),
        "train: bad number": (train.main, [QS, "num_steps=many"], "num_steps"),
        "evaluate: run without a network": (
            evaluate.main, [QS, "--workdir", str(empty_run), "synthetic.images=0",
                            f"dataset_root={tmp / 'nodata'}"], "nodata"),
        "predict: run without a network": (
            predict.main, [str(empty_run), "--images", str(img_dir), "--K", "500,500,320,240",
                           "--detections", str(dets), "--out", str(tmp / "o")], "empty_run"),
        "predict: bad K": (
            predict.main, [str(empty_run), "--images", str(img_dir), "--K", "500,500",
                           "--detections", str(dets), "--out", str(tmp / "o")], "K"),
        "predict: no detections file": (
            predict.main, [str(empty_run), "--images", str(img_dir), "--K", "500,500,320,240",
                           "--detections", str(tmp / "none.json"), "--out", str(tmp / "o")],
            "none.json"),
        "convert: not a checkpoint": (
            convert.main, ["--from-pytorch", str(notpth), "--out", str(tmp / "c")],
            "weights.pth"),
        "convert: missing file": (
            convert.main, ["--from-pytorch", str(tmp / "x.pth"), "--out", str(tmp / "c")],
            "x.pth"),
        "encode: no models folder": (
            encode.main, ["--models", str(tmp / "models"), "--out", str(tmp / "codes")],
            "models"),
        "synthesize: no models folder": (
            synthesize.main, ["--models", str(tmp / "models"), "--out", str(tmp / "s"),
                              "--images", "2"], "models"),
        "synthesize: bad field": (
            synthesize.main, ["--demo", "--out", str(tmp / "s"), "--images", "2", "--set",
                              "distractorz=2"], "distractorz"),
        "render_labels: no dataset": (
            render_labels.main, ["--dataset-root", str(tmp / "nodata"), "--split", "test"],
            "nodata"),
        "sweep: no sweep file": (sweep.main, ["experiments/nope_sweep.py"], "nope_sweep"),
    }




def _names():
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        return list(_cases(pathlib.Path(d)))


@pytest.mark.parametrize("name", _names())
def test_errors_are_one_line_that_names_the_bad_thing(name, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    main, argv, named = _cases(tmp_path)[name]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc not in (0, None), err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("error: ") or ": error: " in ln]
    assert lines, err
    line = lines[0]
    paths = [w for w in line.replace(",", " ").replace("(", " ").replace(")", " ").split()
             if "/" in w]
    assert fits(line, *paths), f"{len(line)} characters: {line}"
    assert named in line, line

"""render_labels: code maps and masks for a BOP split; resume; manifests; real LM-O."""

import shutil

import numpy as np
import pytest

from zebrajax import render_labels
from zebrajax.formats import bop
from zebrajax.formats import codemap
from zebrajax.rendering import labels as labels_lib
from zebrajax.surface import encoding
from zebrajax.surface import folder
from tests.helpers import synthetic_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("ds"), 4, seed=1, labels=False)


def _code_files(root):
    return sorted((root / "train_pbr_codes").rglob("*.png"))


@pytest.mark.slow
def test_code_maps_cover_the_object_with_its_codes(dataset):
    stats = labels_lib.run(str(dataset), "train_pbr", progress=False)
    assert stats["images"] == 4
    encs = {o: encoding.load(dataset / "zebrajax_codes" / f"obj_{o:06d}.npz") for o in (1, 2, 3)}
    n = 0
    for scene_id in bop.list_scenes(dataset, "train_pbr"):
        scene = dataset / "train_pbr" / f"{scene_id:06d}"
        gts = bop.load_scene_gt(scene / "scene_gt.json")
        for im_id, insts in gts.items():
            for gt_id, g in enumerate(insts):
                p = dataset / "train_pbr_codes" / f"{scene_id:06d}" / f"{im_id:06d}_{gt_id:06d}.png"
                codes = codemap.read_code_map(str(p))
                full = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, False))
                obj = codes >= 0
                # Amodal code map == full silhouette (rendered from the upsampled mesh; edge
                # pixels may differ by rounding).
                if full.sum() > 100:
                    assert (obj & full).sum() / (obj | full).sum() > 0.97
                assert set(np.unique(codes[obj]).tolist()) <= set(encs[g.obj_id].face_codes.tolist())
                n += 1
    assert n == len(_code_files(dataset))
    assert (dataset / "train_pbr_codes" / "encodings.json").is_file()


def test_resume_and_workers(dataset, tmp_path):
    labels_lib.run(str(dataset), "train_pbr", progress=False)
    files = _code_files(dataset)
    victim = files[1]
    before = victim.read_bytes()
    victim.unlink()
    stats = labels_lib.run(str(dataset), "train_pbr", progress=False)
    assert stats["skipped"] == 3 and stats["files"] == 1
    assert victim.read_bytes() == before
    out = tmp_path / "par"
    labels_lib.run(str(dataset), "train_pbr", out_dir=str(out), workers=2, progress=False)
    for f in files:
        rel = f.relative_to(dataset / "train_pbr_codes")
        assert (out / rel).read_bytes() == f.read_bytes()


def test_masks_rendered_where_missing(dataset, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(dataset, root)
    scene = root / "train_pbr" / "000000"
    shutil.rmtree(scene / "mask")
    shutil.rmtree(scene / "mask_visib")
    labels_lib.run(str(root), "train_pbr", out_dir=str(tmp_path / "codes"), progress=False)
    checked = 0
    for p in sorted((dataset / "train_pbr" / "000000" / "mask_visib").glob("*.png")):
        new = bop.load_mask(scene / "mask_visib" / p.name)
        old = bop.load_mask(p)
        # Re-rendered in the BOP convention, the synthetic ones in OpenCV's: half a pixel apart.
        if old.sum() > 200:
            assert (new & old).sum() / (new | old).sum() > 0.85
            checked += 1
        else:  # small ones: apart by about half their outline (<= 4 sqrt(area) px)
            assert abs(int(new.sum()) - int(old.sum())) <= 4 * np.sqrt(old.sum()) + 4
    assert checked >= 1


def test_errors(dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="python -m zebrajax.encode"):
        labels_lib.run(str(dataset), "train_pbr", codes_dir=str(tmp_path / "none"),
                          progress=False)
    labels_lib.run(str(dataset), "train_pbr", progress=False)  # labels of the default codes
    other = tmp_path / "codes6"
    folder.encode_folder(folder.find_models(str(dataset / "models")), str(other), bits=6,
                         seed=5, progress=False)
    with pytest.raises(ValueError, match="another encoding"):
        labels_lib.run(str(dataset), "train_pbr", codes_dir=str(other), progress=False)
    assert render_labels.main(["--dataset-root", str(tmp_path), "--split", "x"]) == 2


@pytest.mark.slow
def test_real_lmo_labels(lmo_root, tmp_path):
    root = tmp_path / "lmo"
    shutil.copytree(lmo_root, root)
    models = folder.find_models(str(root / "models"))
    folder.encode_folder({1: models[1]}, str(root / "zebrajax_codes"), bits=12, progress=False)
    labels_lib.run(str(root), "test", objects={1}, progress=False)
    scene = root / "test" / "000002"
    infos = bop.load_scene_gt_info(scene / "scene_gt_info.json")
    gts = bop.load_scene_gt(scene / "scene_gt.json")
    n = 0
    for im_id, insts in gts.items():
        for gt_id, (g, i) in enumerate(zip(insts, infos[im_id])):
            mv = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, True))
            need = i.px_count_visib - (i.px_count_all - i.px_count_valid)
            assert mv.sum() >= 0.95 * need
            if g.obj_id == 1:
                codes = codemap.read_code_map(
                    str(root / "test_codes" / "000002" / f"{im_id:06d}_{gt_id:06d}.png"))
                full = bop.load_mask(bop.mask_path(str(scene), im_id, gt_id, False))
                assert abs(int((codes >= 0).sum()) - int(full.sum())) <= 0.05 * full.sum() + 20
                n += 1
    assert n == 10


def test_a_finished_split_takes_no_lock(dataset):
    """What is missing is checked before the lock: a second evaluation of a finished split does
    not collide with a writer that holds the labels folder; a split with work to do does."""
    import subprocess
    import sys

    from zebrajax import storage

    labels_lib.run(str(dataset), "train_pbr", progress=False)
    out = dataset / "train_pbr_codes"
    hold = ("import sys, time; from zebrajax import storage\n"
            "with storage.folder_lock(sys.argv[1], 'holder'):\n"
            "    print('held', flush=True); time.sleep(60)\n")
    holder = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        stats = labels_lib.run(str(dataset), "train_pbr", progress=False)
        assert stats["files"] == 0 and stats["skipped"] == stats["images"]
        victim = _code_files(dataset)[0]
        victim.unlink()
        with pytest.raises(storage.FolderLocked, match="holder"):
            labels_lib.run(str(dataset), "train_pbr", progress=False)
    finally:
        holder.kill()
        holder.wait()
    assert labels_lib.run(str(dataset), "train_pbr", progress=False)["files"] >= 1
    assert victim.exists()

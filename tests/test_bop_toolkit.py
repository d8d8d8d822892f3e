"""Our matching, recall, AR and symmetry sets against the BOP toolkit's own functions
(``../shared/vendor/bop_toolkit``: ``pose_matching.match_poses(_scene)``,
``score.calc_localization_scores``, ``pose_error.mssd / mspd``, ``misc.get_symmetry_transformations``)
on multi-instance cases: several instances of one object per image, duplicate and missing
estimates, tied scores, errors on and next to a threshold."""

import math

import numpy as np
import pytest

from zebrajax.evaluation import matching, metrics, scoring
from zebrajax.formats import bop, results
from zebrajax.pose.predictor import Pose

MSSD_TH = metrics.bop_thresholds()["mssd"]


def _near(rng, th):
    """An error on, just below, just above or far from a threshold, or a random one."""
    k = rng.integers(6)
    return [th, np.nextafter(th, 0), np.nextafter(th, 1), th / 2, th * 3,
            rng.uniform(0, 2 * th)][k]


def _random_image(rng, n_gt, th):
    """(scores, {gt_id: error} per estimate, valid list): duplicates, ties, misses."""
    n_est = int(rng.integers(0, 6))
    scores = [float(rng.choice([0.2, 0.5, 0.9])) for _ in range(n_est)]
    errors = []
    for _ in range(n_est):
        e = {g: float(_near(rng, th)) for g in range(n_gt)}
        if n_gt > 1 and rng.random() < 0.3:  # the same error to two instances
            e[1] = e[0]
        errors.append(e)
    if n_est > 1 and rng.random() < 0.3:  # a duplicate estimate
        scores[1], errors[1] = scores[0], dict(errors[0])
    valid = [bool(rng.random() < 0.8) for _ in range(n_gt)]
    return scores, errors, valid


def test_greedy_match_is_the_toolkits(bop_toolkit):
    _, pose_matching, _, _ = bop_toolkit
    rng = np.random.default_rng(0)
    differs_from_lowest_error = 0
    for _ in range(3000):
        th = float(rng.choice(MSSD_TH))
        n_gt = int(rng.integers(1, 5))
        scores, errors, valid = _random_image(rng, n_gt, th)
        errs = [{"est_id": k, "score": s, "errors": {g: [e] for g, e in err.items()},
                 "gt_visib_fracts": {g: 1.0 for g in err}}
                for k, (s, err) in enumerate(zip(scores, errors))]
        want = {m["gt_id"]: m["est_id"] for m in pose_matching.match_poses(errs, [th], 0, valid)}
        got = matching.greedy_match(scores, errors, th, [g for g in range(n_gt) if valid[g]])
        assert got == want, (scores, errors, valid, th)
        # The pairing once for all by lowest error, then thresholded (what scoring did before):
        once = matching.greedy_match(scores, errors, np.inf, [g for g in range(n_gt) if valid[g]])
        differs_from_lowest_error += sum(errors[k][g] < th for g, k in once.items()) != len(got)
    assert differs_from_lowest_error > 0  # the cases include ones where the two rules differ


def test_error_ties_go_to_the_lowest_gt_id_as_the_toolkits(bop_toolkit):
    """Exact ties of error: the toolkit lists each estimate's errors in gt-id order (its
    ``calc_errors`` loop) and keeps the first lowest, so the lowest gt id wins; ours gives the
    same match whatever order our error dicts are in."""
    _, pose_matching, _, _ = bop_toolkit
    rng = np.random.default_rng(1)
    for _ in range(500):
        n_gt, n_est = int(rng.integers(2, 5)), int(rng.integers(1, 4))
        tied = float(rng.choice([0.05, 0.1, 0.2]))
        scores = [float(rng.choice([0.3, 0.7])) for _ in range(n_est)]
        errors = [{g: tied if rng.random() < 0.7 else float(rng.uniform(0, 0.4))
                   for g in range(n_gt)} for _ in range(n_est)]
        valid = [bool(rng.random() < 0.9) for _ in range(n_gt)]
        errs = [{"est_id": k, "score": s, "errors": {g: [e] for g, e in sorted(err.items())},
                 "gt_visib_fracts": {g: 1.0 for g in err}}
                for k, (s, err) in enumerate(zip(scores, errors))]
        want = {m["gt_id"]: m["est_id"] for m in pose_matching.match_poses(errs, [0.3], 0, valid)}
        reversed_dicts = [dict(sorted(e.items(), reverse=True)) for e in errors]
        got = matching.greedy_match(scores, reversed_dicts, 0.3,
                                    [g for g in range(n_gt) if valid[g]])
        assert got == want, (scores, errors, valid)
    # The plain case: one estimate tied between instances 2 and 0 goes to instance 0.
    assert matching.greedy_match([1.0], [{2: 0.1, 0: 0.1}], 0.3, [0, 2]) == {0: 0}


def _toolkit_ar(bop_toolkit, scenes, n_thresholds=MSSD_TH):
    """AR of the toolkit's eval_calc_scores.py logic: per threshold, match_poses_scene over every
    scene and calc_localization_scores' pooled recall (n_top = -1: all valid GTs are targets)."""
    _, pose_matching, score, _ = bop_toolkit
    recalls = []
    for th in n_thresholds:
        matches = []
        for scene_id, (scene_gt, scene_gt_info, valid, scene_errs) in scenes.items():
            matches += pose_matching.match_poses_scene(scene_id, scene_gt, scene_gt_info, valid,
                                                       scene_errs, [th], -1)
        obj_ids = sorted({m["obj_id"] for m in matches})
        recalls.append(score.calc_localization_scores(list(scenes), obj_ids, matches, -1,
                                                      do_print=False)["recall"])
    return float(np.mean(recalls))


def test_pooled_ar_is_the_toolkits_with_repeated_objects(bop_toolkit):
    """Scenes of images with 1-3 instances of each of 3 objects, targets the most visible
    ``inst_count`` of them, 0-4 estimates per object and image (more than targets, fewer, none)."""
    rng = np.random.default_rng(1)
    for case in range(30):
        scenes, items = {}, []
        for scene_id in (1, 2):
            scene_gt, scene_gt_info, valid, scene_errs = {}, {}, {}, []
            for im_id in range(int(rng.integers(1, 5))):
                objs = [o for o in (1, 2, 3) for _ in range(int(rng.integers(0, 4)))]
                rng.shuffle(objs)
                scene_gt[im_id] = [{"obj_id": int(o)} for o in objs]
                vis = rng.uniform(0, 1, len(objs)).round(2)
                scene_gt_info[im_id] = [{"visib_fract": float(v)} for v in vis]
                valid[im_id] = [False] * len(objs)
                for o in (1, 2, 3):
                    ids = [g for g in range(len(objs)) if objs[g] == o]
                    if not ids:
                        continue
                    # inst_count of the BOP19 targets: the most visible ones (visib_gt_min -1)
                    tgt = sorted(ids, key=lambda g: -vis[g])[: int(rng.integers(0, len(ids) + 1))]
                    for g in tgt:
                        valid[im_id][g] = True
                    scores, errors = [], []
                    for k in range(int(rng.integers(0, 5))):
                        scores.append(float(rng.choice([0.3, 0.6, 0.6, 0.8])))
                        errors.append({g: float(_near(rng, float(rng.choice(MSSD_TH))))
                                       for g in ids})
                        scene_errs.append({"im_id": im_id, "obj_id": o,
                                           "est_id": len(scene_errs), "score": scores[-1],
                                           "errors": {g: [e] for g, e in errors[-1].items()},
                                           "gt_visib_fracts": {g: float(vis[g]) for g in ids}})
                    items.append(matching.ImageObject(
                        scene_id, im_id, o, tuple(sorted(tgt)), tuple(scores),
                        tuple({"mssd": e} for e in errors)))
            scenes[scene_id] = (scene_gt, scene_gt_info, valid, scene_errs)
        n = sum(sum(v) for s in scenes.values() for v in s[2].values())
        want = _toolkit_ar(bop_toolkit, scenes)
        got = matching.average_recall(items, "mssd", MSSD_TH, n)
        assert abs(got - want) <= 1e-9, (case, got, want)


def _sym_info():
    """An object with a discrete flip and a continuous symmetry about an offset axis."""
    flip = np.eye(4)
    flip[:3, :3] = np.diag([1.0, -1.0, -1.0])
    flip[:3, 3] = [0.0, 4.0, -2.0]
    info = {"diameter": 120.0, "symmetries_discrete": [flip.reshape(-1).tolist()],
            "symmetries_continuous": [{"axis": [0.0, 0.0, 1.0], "offset": [3.0, -1.0, 0.0]}]}
    ours = bop.ModelInfo(1, 120.0, np.zeros(3), np.ones(3), (flip,),
                         ({"axis": np.array([0.0, 0.0, 1.0]), "offset": np.array([3.0, -1.0, 0.0])},))
    return info, ours


@pytest.mark.parametrize("step", [0.01, 0.1])
def test_symmetry_set_is_the_toolkits(bop_toolkit, step):
    *_, misc = bop_toolkit
    info, ours = _sym_info()
    want = misc.get_symmetry_transformations(info, step)
    got = bop.symmetry_transforms(ours, step)
    assert len(got) == len(want) == 2 * math.ceil(math.pi / step)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g["R"], w["R"], atol=1e-12)
        np.testing.assert_allclose(g["t"], w["t"], atol=1e-9)


def test_image_errors_and_ar_from_poses_are_the_toolkits(bop_toolkit):
    """From poses to AR: three instances of a symmetric object in one image, four estimates
    (one a duplicate), MSSD / MSPD by the toolkit's pose_error on its symmetry set, normalised
    and matched by it, against scoring.image_object + matching."""
    pose_error, _, _, misc = bop_toolkit
    rng = np.random.default_rng(2)
    info, ours = _sym_info()
    syms_toolkit = misc.get_symmetry_transformations(info, 0.01)
    pts = rng.uniform(-50, 50, (300, 3))
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    width = 720  # MSPD x 640 / width, as for T-LESS

    def rot(scale):
        a = rng.normal(size=3) * scale
        R, _ = np.linalg.qr(np.eye(3) + np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]))
        return R * np.sign(np.diag(R))

    gts = [bop.GTInstance(1, rot(1.0), np.array([x, 10.0, 800.0])) for x in (-150.0, 0.0, 150.0)]
    near = [(g.R @ rot(0.05), g.t + rng.normal(0, 8, 3)) for g in gts]
    poses = [Pose(near[0][0], near[0][1], 0.9, 10, 10, True),
             Pose(near[0][0], near[0][1], 0.9, 10, 10, True),  # a duplicate of the best
             Pose(near[2][0], near[2][1], 0.4, 10, 10, True),
             Pose(rot(1.0), np.array([0.0, 0.0, 600.0]), 0.7, 10, 10, True),
             Pose(np.eye(3), np.zeros(3), 0.95, 0, 0, False)]  # failed: not an estimate
    info_g = bop.GTInfo(np.zeros(4), np.zeros(4), 1, 1, 1, 0.9)
    work = scoring.ImageWork(3, "", 7, [(g_id, g, info_g) for g_id, g in enumerate(gts)],
                             bop.Camera(K))
    facts = scoring.ObjectFacts(1, 120.0, True, bop.symmetry_transforms(ours), pts, pts)
    item = scoring.image_object(work, scoring.by_score(poses), facts, width)
    ok = [p for p in scoring.by_score(poses) if p.ok]
    assert len(item.scores) == 4
    scene_errs = []
    for k, p in enumerate(ok):
        e_mssd = {g: pose_error.mssd(p.R, p.t.reshape(3, 1), gt.R, gt.t.reshape(3, 1), pts,
                                     syms_toolkit) / 120.0 for g, gt in enumerate(gts)}
        e_mspd = {g: pose_error.mspd(p.R, p.t.reshape(3, 1), gt.R, gt.t.reshape(3, 1), K, pts,
                                     syms_toolkit) * 640.0 / width for g, gt in enumerate(gts)}
        for g in range(3):
            assert abs(item.errors[k]["mssd"][g] - e_mssd[g]) <= 1e-9
            assert abs(item.errors[k]["mspd"][g] - e_mspd[g]) <= 1e-9
        scene_errs.append((k, p.score, e_mssd, e_mspd))
    for error, ths in (("mssd", MSSD_TH), ("mspd", metrics.bop_thresholds()["mspd"])):
        errs = [{"im_id": 7, "obj_id": 1, "est_id": k, "score": s,
                 "errors": {g: [v] for g, v in (a if error == "mssd" else b).items()},
                 "gt_visib_fracts": {g: 0.9 for g in range(3)}} for k, s, a, b in scene_errs]
        scenes = {3: ({7: [{"obj_id": 1}] * 3}, {7: [{"visib_fract": 0.9}] * 3},
                      {7: [True] * 3}, errs)}
        want = _toolkit_ar(bop_toolkit, scenes, ths)
        assert abs(matching.average_recall([item], error, ths) - want) <= 1e-9
        assert abs(scoring.bop19_ar([item])[f"ar_{error}"] - want) <= 1e-9


def toolkit_ar_on_csv(bop_toolkit, root, csv_path, objects) -> dict:
    """{"ar_mssd", "ar_mspd", "targets"} of a BOP results CSV by the toolkit's own steps
    (eval_calc_errors + eval_calc_scores, BOP19 settings): errors by ``pose_error`` on the
    ``models_eval`` points and symmetry sets, the top ``inst_count`` estimates per target, valid
    ground truth the most visible ``inst_count`` instances, ``match_poses_scene`` and
    ``calc_localization_scores`` per threshold."""
    import json
    import os

    from zebrajax.surface import meshes

    pose_error, pose_matching, score, misc = bop_toolkit
    with open(os.path.join(root, "models_eval", "models_info.json")) as f:
        info = {int(k): v for k, v in json.load(f).items()}
    with open(os.path.join(root, "test_targets_bop19.json")) as f:
        targets = json.load(f)
    rows = results.read_bop_csv(csv_path)
    pts = {o: meshes.load_mesh(os.path.join(root, "models_eval", f"obj_{o:06d}.ply")).vertices
           for o in objects}
    syms = {o: misc.get_symmetry_transformations(info[o], 0.01) for o in objects}
    out = {}
    for error, ths in (("mssd", MSSD_TH), ("mspd", metrics.bop_thresholds()["mspd"])):
        recalls = []
        for th in ths:
            matches = []
            for scene_id in sorted({t["scene_id"] for t in targets}):
                sdir = os.path.join(root, "test", f"{scene_id:06d}")
                with open(os.path.join(sdir, "scene_gt.json")) as f:
                    scene_gt = {int(k): v for k, v in json.load(f).items()}
                with open(os.path.join(sdir, "scene_gt_info.json")) as f:
                    gt_info = {int(k): v for k, v in json.load(f).items()}
                with open(os.path.join(sdir, "scene_camera.json")) as f:
                    cams = {int(k): v for k, v in json.load(f).items()}
                tg = {(t["im_id"], t["obj_id"]): t["inst_count"] for t in targets
                      if t["scene_id"] == scene_id}
                ims = sorted({i for i, _ in tg})
                valid, errs = {}, []
                for im in ims:
                    gts = scene_gt[im]
                    order = sorted(range(len(gts)), key=lambda g: gt_info[im][g]["visib_fract"],
                                   reverse=True)
                    left = {o: c for (i, o), c in tg.items() if i == im}
                    valid[im] = [False] * len(gts)
                    for g in order:
                        o = gts[g]["obj_id"]
                        if left.get(o, 0) > 0:
                            valid[im][g], left[o] = True, left[o] - 1
                    K = np.array(cams[im]["cam_K"], float).reshape(3, 3)
                    for o in {o for (i, o) in tg if i == im}:
                        ests = sorted([r for r in rows if (r["scene_id"], r["im_id"], r["obj_id"])
                                       == (scene_id, im, o)], key=lambda r: -r["score"])
                        for r in ests[: tg[(im, o)]]:
                            e = {}
                            for g, gt in enumerate(gts):
                                if gt["obj_id"] != o or o not in pts:
                                    continue
                                Rg = np.array(gt["cam_R_m2c"], float).reshape(3, 3)
                                tgt = np.array(gt["cam_t_m2c"], float).reshape(3, 1)
                                t = r["t"].reshape(3, 1)
                                if error == "mssd":
                                    v = pose_error.mssd(r["R"], t, Rg, tgt, pts[o], syms[o])
                                    v /= float(info[o]["diameter"])
                                else:
                                    v = pose_error.mspd(r["R"], t, Rg, tgt, K, pts[o], syms[o])
                                    v *= 640.0 / 640.0  # LM-O images are 640 wide
                                e[g] = [v]
                            errs.append({"im_id": im, "obj_id": o, "est_id": len(errs),
                                         "score": r["score"], "errors": e,
                                         "gt_visib_fracts": {g: gt_info[im][g]["visib_fract"]
                                                             for g in e}})
                matches += pose_matching.match_poses_scene(
                    scene_id, {i: scene_gt[i] for i in ims}, {i: gt_info[i] for i in ims}, valid,
                    errs, [th], -1)
            recalls.append(score.calc_localization_scores(
                sorted({m["scene_id"] for m in matches}), sorted({m["obj_id"] for m in matches}),
                matches, -1, do_print=False)["recall"])
            out["targets"] = score.calc_localization_scores(
                sorted({m["scene_id"] for m in matches}), sorted({m["obj_id"] for m in matches}),
                matches, -1, do_print=False)["targets_count"]
        out[f"ar_{error}"] = float(np.mean(recalls))
    return out

"""The public inference API (implemented in :mod:`zebrajax.pose.predictor`), and the command
that poses a folder of photos (:mod:`zebrajax.pose.photos`).

    from zebrajax import predict
    predictor = predict.load("runs/ycbv/obj_000002")          # a training workdir (or checkpoint)
    poses = predictor.predict(image_rgb, K, boxes)             # boxes: (N, 4) x, y, w, h px
    router = predict.load("runs/ycbv")                        # a run folder: all its objects
    poses = router.predict(image_rgb, K, boxes, obj_ids=ids)  # each box by its object's network
    for p in poses:
        print(p.ok, p.R, p.t, p.score, p.inliers, p.reason)    # ok=False with a reason

``load`` restores the network's parameters and BatchNorm statistics only (no optimizer state).

    python -m zebrajax.predict RUN --images DIR_OR_FILES --detections FILE --out OUT \\
        [--camera camera.json|scene_camera.json | --K fx,fy,cx,cy]

writes ``OUT/poses.csv`` (BOP19), ``OUT/poses.json`` and ``OUT/overlays/<image>.png``.
"""

from __future__ import annotations

import argparse
import os
import sys

from zebrajax import config as config_lib
from zebrajax.model.checkpoint import ENCODING_FILE
from zebrajax.pose import photos, pnp
from zebrajax.pose.predictor import (ObjectRouter, Pose, Predictor, check_image, check_K,
                                     from_variables, load, pose_problem)

__all__ = ["ENCODING_FILE", "ObjectRouter", "Pose", "Predictor", "check_K", "check_image",
           "from_variables", "load", "pose_problem"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m zebrajax.predict",
        description="Pose the detections of photos with a trained (or converted) run.")
    p.add_argument("run", help="a run folder (obj_XXXXXX/ or all_objects/), a network's workdir "
                               "or a checkpoint")
    p.add_argument("--images", nargs="+", required=True,
                   help="image files or folders (BOP layout SSSSSS/rgb/IIIIII.png, or files "
                        "named by their image id)")
    p.add_argument("--detections", required=True, help="BOP'22 or legacy detection JSON")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--camera", default=None,
                   help="camera.json (one camera) or scene_camera.json (K per image id); "
                        "default: each BOP scene's scene_camera.json")
    p.add_argument("--K", default=None, help="fx,fy,cx,cy of the one camera of all images")
    p.add_argument("--solver", default=None, choices=pnp.SOLVERS,
                   help="default: the run's pnp.solver")
    p.add_argument("--checkpoint", default="auto", type=config_lib.checkpoint_arg,
                   help="auto, best, last or a step number")
    p.add_argument("--min-score", type=float, default=0.0,
                   help="pose only detections with at least this score")
    p.add_argument("--no-overlays", action="store_true", help="write no pictures")
    args = p.parse_intermixed_args(argv)
    try:
        images = photos.find_images(args.images)
        ids = [photos.image_ids(f) for f in images]
        Ks = photos.cameras_for(images, ids, args.camera, args.K)
        if not os.path.isfile(args.detections):  # before the network is read
            raise FileNotFoundError(f"detections file not found: {args.detections}")
        router = (load(args.run, step=args.checkpoint) if isinstance(args.checkpoint, int)
                  else load(args.run, which=args.checkpoint))
        if isinstance(router, Predictor):
            router = ObjectRouter({router.obj_id: router})
        ids, per_image, notes = photos.plan(images, args.detections, router.objects,
                                            args.min_score)
        if notes["other_objects"]:
            print("warning: skipped the detections of objects this run does not hold: "
                  + ", ".join(f"obj {o} ({n})" for o, n in notes["other_objects"].items())
                  + f"; it holds {list(router.objects)}", file=sys.stderr)
        out = photos.run(router, images, Ks, ids, per_image, args.out, solver=args.solver,
                         overlays=not args.no_overlays)
    except config_lib.USER_ERRORS as e:
        return config_lib.cli_error(e)
    failed = sum(out["failed"].values())
    why = ", ".join(f"{n} {r}" for r, n in out["failed"].items())
    print(f"posed {out['posed']} of {out['detections']} detections in {out['images']} images"
          + (f" ({failed} failed: {why})" if failed else "")
          + (f", {notes['below_min_score']} below --min-score" if notes["below_min_score"] else "")
          + f"; wrote {args.out}/poses.csv"
          + ("" if args.no_overlays else f" and {out['images']} overlays in {args.out}/overlays"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The public inference API (implemented in :mod:`zebrajax.pose.predictor`).

    from zebrajax import predict
    predictor = predict.load("runs/ycbv/obj_000002")          # a training workdir (or checkpoint)
    poses = predictor.predict(image_rgb, K, boxes)             # boxes: (N, 4) x, y, w, h px
    router = predict.load("runs/ycbv")                        # a run folder: all its objects
    poses = router.predict(image_rgb, K, boxes, obj_ids=ids)  # each box by its object's network
    for p in poses:
        print(p.ok, p.R, p.t, p.score, p.inliers, p.reason)    # ok=False with a reason

``load`` restores the network's parameters and BatchNorm statistics only (no optimizer state).
"""

from zebrajax.model.checkpoint import ENCODING_FILE
from zebrajax.pose.predictor import (ObjectRouter, Pose, Predictor, check_image, check_K,
                                     from_variables, load, pose_problem)

__all__ = ["ENCODING_FILE", "ObjectRouter", "Pose", "Predictor", "check_K", "check_image",
           "from_variables", "load", "pose_problem"]

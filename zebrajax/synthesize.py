"""Synthetic BOP training data from CAD models: ``python -m zebrajax.synthesize``.

    python -m zebrajax.synthesize --models BOP/lmo/models --out synth/lmo --images 2000
    python -m zebrajax.synthesize --demo --out synth/demo --images 200     # built-in objects
    python -m zebrajax.synthesize --models BOP/lmo/models --out synth/lmo --images 2000 \
        --views table --set distractors=6 occluders=2 random_materials=true camera_effects=true

See :mod:`zebrajax.rendering.synthesis` for what is written and how runs resume.
"""

from __future__ import annotations

import argparse
import os
import sys

from zebrajax import config
from zebrajax.rendering.synthesis import SynthConfig, synthesize

LMO_K = (572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0)  # LM-O's camera


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.synthesize",
                                description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--models", help="BOP models folder (obj_XXXXXX.ply + models_info.json, mm)")
    src.add_argument("--demo", action="store_true", help="use the built-in demo objects")
    p.add_argument("--out", required=True, help="output BOP dataset root")
    p.add_argument("--images", type=int, required=True, help="number of images")
    p.add_argument("--split", default="train_pbr")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", default="", help="comma-separated obj ids (default: all)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--K", default="", help="fx,fy,cx,cy (default: LM-O's)")
    p.add_argument("--min-objects", type=int, default=3)
    p.add_argument("--max-objects", type=int, default=6)
    p.add_argument("--images-per-scene", type=int, default=1000)
    p.add_argument("--rgb-format", choices=["jpg", "png"], default="jpg")
    p.add_argument("--backgrounds", default="",
                   help="folder of background images, 'skimage' (its sample photos) or "
                        "'ufoai' (Debian's ufoai-textures); "
                        "default: procedural backgrounds only")
    p.add_argument("--views", choices=["sphere", "upper", "table"], default="sphere",
                   help="uniform rotations, views from the upper hemisphere (objects upright), "
                        "or table-top scenes (zebrajax.rendering.scenes)")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="any other field of the config's synthetic section, e.g. distractors=6 "
                        "occluders=2 camera_effects=true distance=500,1300")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--backend", default=None, choices=["egl", "osmesa"])
    args = p.parse_args(argv)
    K = ()  # LM-O's focal lengths scaled to the width, centred
    if args.K:
        fx, fy, cx, cy = (float(x) for x in args.K.split(","))
        K = (fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)
    elif (args.width, args.height) == (640, 480):
        K = LMO_K
    section = {**config.base().synthetic, "models": args.models or "", "demo": args.demo,
               "images": args.images, "width": args.width, "height": args.height, "K": K,
               "min_objects": args.min_objects, "max_objects": args.max_objects,
               "images_per_scene": args.images_per_scene, "rgb_format": args.rgb_format,
               "backgrounds": args.backgrounds, "views": args.views, "workers": args.workers}
    objects = {int(x) for x in args.objects.split(",") if x.strip()} or None
    try:
        fields = config.base().synthetic
        fields.update(section)
        config.apply_overrides(fields, args.set)
        cfg = SynthConfig(**fields)
        stats = synthesize(cfg, args.out, args.images, args.split, args.seed, objects,
                           args.backend)
    except config.USER_ERRORS as e:
        return config.cli_error(e)
    print(f"{stats['images']} images in {os.path.join(args.out, args.split)}: "
          f"{stats['images'] - stats['skipped']} rendered, {stats['skipped']} already there")
    return 0


if __name__ == "__main__":
    sys.exit(main())

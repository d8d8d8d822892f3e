"""Prerender the training labels of a BOP split: ``python -m zebrajax.render_labels``.

    python -m zebrajax.render_labels --dataset-root BOP/lmo --split train_pbr [--workers 4]

See :mod:`zebrajax.rendering.labels` for what is rendered, where, and how runs resume.
"""

from __future__ import annotations

import argparse
import sys

from zebrajax import config
from zebrajax.rendering.labels import run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.render_labels",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset-root", required=True, help="BOP dataset folder (holds models/)")
    p.add_argument("--split", required=True, help="split folder, e.g. train_pbr or test")
    p.add_argument("--codes", default=None, help="surface encodings (default ROOT/zebrajax_codes)")
    p.add_argument("--out", default=None, help="code-map folder (default ROOT/SPLIT_codes)")
    p.add_argument("--objects", default="",
                   help="comma-separated obj ids to label (default: every object of the split)")
    p.add_argument("--scenes", default="", help="comma-separated scene ids (default: all)")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--backend", default=None, choices=["egl", "osmesa"], help="OpenGL platform")
    p.add_argument("--symmetry-aware", action="store_true",
                   help="code maps of symmetric objects (symmetries in models_info.json) from "
                        "their canonical poses, as the official v2 labels (default --out: "
                        "ROOT/SPLIT_codes_sym)")
    args = p.parse_args(argv)
    ids = lambda s: {int(x) for x in s.split(",") if x.strip()} or None  # noqa: E731
    try:
        stats = run(args.dataset_root, args.split, args.codes, args.out, ids(args.objects),
                    ids(args.scenes), args.workers, args.backend,
                    symmetry_aware=args.symmetry_aware)
    except config.USER_ERRORS as e:
        return config.cli_error(e)
    print(f"{stats['images']} images: {stats['images'] - stats['skipped']} rendered, "
          f"{stats['skipped']} already done, {stats['files']} files written")
    return 0


if __name__ == "__main__":
    sys.exit(main())

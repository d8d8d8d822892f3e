"""Encode every object of a BOP models folder: ``python -m zebrajax.encode``.

    python -m zebrajax.encode --models BOP/lmo/models --out BOP/lmo/zebrajax_codes [--bits 16]
    python -m zebrajax.encode --demo --out /tmp/zebrajax_demo      # the built-in demo objects

Writes ``OUT/obj_XXXXXX.npz`` per object (format: ``zebrajax.surface.encoding.save``).  Objects
already encoded with the same settings are skipped unless ``--force``; a file made with other
settings is an error (re-run with ``--force`` to replace it).
"""

from __future__ import annotations

import argparse
import sys

from zebrajax import config
from zebrajax.surface import encoding
from zebrajax.surface.folder import encode_folder, find_models


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.encode",
                                description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--models", help="BOP models folder with obj_XXXXXX.ply files (mm)")
    src.add_argument("--demo", action="store_true", help="encode the built-in demo objects")
    p.add_argument("--out", required=True, help="output folder for obj_XXXXXX.npz")
    p.add_argument("--bits", type=int, default=encoding.DEFAULT_BITS, help="code length d (16)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the 2-means (0)")
    p.add_argument("--objects", default="", help="comma-separated obj ids to encode (default: all)")
    p.add_argument("--force", action="store_true", help="re-encode objects that already exist")
    args = p.parse_args(argv)
    try:
        models = None
        if args.models:
            models = find_models(args.models)
        if args.objects:
            wanted = {int(x) for x in args.objects.split(",") if x.strip()}
            if models is not None:
                unknown = sorted(wanted - set(models))
                if unknown:
                    raise ValueError(f"{args.models}: no model for obj ids {unknown}")
                models = {k: v for k, v in models.items() if k in wanted}
        rows = encode_folder(models, args.out, args.bits, args.seed, args.force, args.demo)
    except config.USER_ERRORS as e:
        return config.cli_error(e)
    for r in rows:
        if r["status"] == "encoded":
            print(
                f"obj {r['obj_id']:>3}: {r['vertices_before']:>7} -> "
                f"{r['vertices_after']:>7} vertices "
                f"({r['subdivisions']} subdivisions), 2^{args.bits} groups of "
                f"{r['group_size'][0]}-{r['group_size'][1]} vertices, "
                f"{r['seconds']:.2f} s -> {r['path']}"
            )
            if r["dropped_vertices"]:
                print(f"         {r['dropped_vertices']} vertices that no face uses were left out")
        else:
            print(f"obj {r['obj_id']:>3}: {r['status']} -> {r['path']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Encode every object of a BOP models folder: ``python -m zebrajax.encode``.

    python -m zebrajax.encode --models BOP/lmo/models --out BOP/lmo/zebrajax_codes [--bits 16]
    python -m zebrajax.encode --demo --out /tmp/zebrajax_demo      # the built-in demo objects

Writes ``OUT/obj_XXXXXX.npz`` per object (format: ``zebrajax.encoding.save``).  Objects already
encoded with the same settings are skipped unless ``--force``; a file made with other settings is
an error (re-run with ``--force`` to replace it).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

import numpy as np

from zebrajax import encoding

_MODEL_RE = re.compile(r"^obj_(\d{6})\.(ply|obj|off|stl|glb|gltf)$", re.IGNORECASE)


def find_models(models_dir: str) -> dict[int, str]:
    """obj_id -> mesh path for the ``obj_XXXXXX.<ext>`` files of a BOP models folder."""
    if not os.path.isdir(models_dir):
        raise ValueError(f"models folder not found: {models_dir}")
    found: dict[int, str] = {}
    for name in sorted(os.listdir(models_dir)):
        m = _MODEL_RE.match(name)
        if m:
            obj_id = int(m.group(1))
            # Prefer .ply (BOP) when several formats of one object exist.
            if obj_id not in found or name.lower().endswith(".ply"):
                found[obj_id] = os.path.join(models_dir, name)
    if not found:
        raise ValueError(f"{models_dir}: no obj_XXXXXX.ply (or .obj/.off/.stl/.glb) files")
    return found


def output_path(out_dir: str, obj_id: int) -> str:
    return os.path.join(out_dir, f"obj_{obj_id:06d}.npz")


def _existing_matches(path: str, bits: int, seed: int) -> bool:
    """Whether ``path`` is a finished encoding with these settings (raises if it differs)."""
    if not os.path.exists(path):
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            got = (int(z["format_version"]), int(z["bits"]), int(z["seed"]))
    except Exception as e:
        raise ValueError(f"{path}: exists but is unreadable ({e}); re-run with --force") from e
    if got != (encoding.FORMAT_VERSION, bits, seed):
        raise ValueError(
            f"{path}: exists with format_version/bits/seed {got}, asked for "
            f"{(encoding.FORMAT_VERSION, bits, seed)}; re-run with --force to replace it"
        )
    return True


def encode_folder(
    models: dict[int, str] | None,
    out_dir: str,
    bits: int = encoding.DEFAULT_BITS,
    seed: int = 0,
    force: bool = False,
    demo: bool = False,
    progress: bool = True,
) -> list[dict]:
    """Encode objects into ``out_dir``; returns one summary dict per object."""
    from tqdm import tqdm

    from zebrajax import demo as demo_lib
    from zebrajax import meshes

    os.makedirs(out_dir, exist_ok=True)
    ids = sorted(demo_lib.DEMO_NAMES) if demo else sorted(models)
    rows = []
    bar = tqdm(ids, desc="encode", unit="obj", disable=not progress, file=sys.stderr)
    for obj_id in bar:
        out = output_path(out_dir, obj_id)
        if not force and _existing_matches(out, bits, seed):
            rows.append({"obj_id": obj_id, "status": "skipped (exists)", "path": out})
            continue
        bar.set_postfix_str(f"obj {obj_id}")
        t0 = time.perf_counter()
        mesh = demo_lib.demo_mesh(obj_id) if demo else meshes.load_mesh(models[obj_id])
        enc = encoding.encode_mesh(mesh, bits=bits, seed=seed)
        encoding.save(enc, out)
        sizes = np.bincount(enc.vertex_codes, minlength=enc.num_classes)
        rows.append({
            "obj_id": obj_id, "status": "encoded", "path": out,
            "vertices_before": enc.source_vertices, "vertices_after": int(enc.vertices.shape[0]),
            "faces_after": int(enc.faces.shape[0]), "subdivisions": enc.subdivisions,
            "group_size": (int(sizes.min()), int(sizes.max())),
            "seconds": time.perf_counter() - t0,
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zebrajax.encode", description=__doc__.split("\n\n")[0])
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
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in rows:
        if r["status"] == "encoded":
            print(
                f"obj {r['obj_id']:>3}: {r['vertices_before']:>7} -> {r['vertices_after']:>7} vertices "
                f"({r['subdivisions']} subdivisions), 2^{args.bits} groups of "
                f"{r['group_size'][0]}-{r['group_size'][1]} vertices, {r['seconds']:.2f} s -> {r['path']}"
            )
        else:
            print(f"obj {r['obj_id']:>3}: {r['status']} -> {r['path']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

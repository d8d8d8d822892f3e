"""A BOP models folder: find its ``obj_XXXXXX`` meshes and encode them all.

Writes ``OUT/obj_XXXXXX.npz`` per object (format: :func:`zebrajax.surface.encoding.save`).
Objects already encoded with the same settings are skipped unless ``force``; a file made with
other settings is an error (re-run with ``force`` to replace it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import sys
import time

import numpy as np
from tqdm import tqdm

from zebrajax.surface import demo as demo_lib
from zebrajax.surface import encoding, meshes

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


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _existing_matches(path: str, bits: int, seed: int, mesh_path: str | None = None) -> bool:
    """Whether ``path`` is a finished encoding with these settings, of the mesh file
    ``mesh_path`` (raises if it differs)."""
    if not os.path.exists(path):
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            got = (int(z["format_version"]), int(z["bits"]), int(z["seed"]))
            recorded = str(z["source_sha256"]) if "source_sha256" in z.files else ""
    except Exception as e:
        raise ValueError(f"{path}: exists but is unreadable ({e}); re-run with --force") from e
    if mesh_path is not None:
        if not recorded:
            print(f"warning: {path} records no mesh hash (an older zebrajax wrote it), so it "
                  f"cannot be checked against {mesh_path}; re-encode with --force to record it",
                  file=sys.stderr)
        elif recorded != file_sha256(mesh_path):
            raise ValueError(
                f"{path}: encodes another mesh than {mesh_path} (SHA-256 {recorded[:12]}... "
                f"against {file_sha256(mesh_path)[:12]}...); give each dataset its own codes "
                "folder, or re-encode with --force if the mesh changed on purpose")
    if got != (encoding.FORMAT_VERSION, bits, seed):
        raise ValueError(
            f"{path}: exists with format_version/bits/seed {got}, asked for "
            f"{(encoding.FORMAT_VERSION, bits, seed)}; encode into another folder (training: "
            f"codes_dir={{dataset_root}}/zebrajax_codes_{bits}, with its own labels_suffix), "
            "since labels and trained runs made from this file depend on it"
        )
    return True


def _info_diameter(mesh_path: str, obj_id: int) -> float | None:
    """The object's diameter in the ``models_info.json`` beside its mesh, if there is one."""
    path = os.path.join(os.path.dirname(os.path.abspath(mesh_path)), "models_info.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        info = json.load(f)
    entry = info.get(str(obj_id))
    return float(entry["diameter"]) if isinstance(entry, dict) and "diameter" in entry else None


def labels_using(path: str) -> list[str]:
    """The label folders beside the encodings folder (``{dataset_root}/*/encodings.json``, as
    :mod:`zebrajax.rendering.labels` records them) that were rendered from encoding ``path``."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(path)))
    out = []
    for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        manifest = os.path.join(root, name, "encodings.json")
        if os.path.isfile(manifest):
            try:
                with open(manifest) as f:
                    entries = json.load(f)
            except (OSError, ValueError):
                continue
            if any(isinstance(e, dict) and e.get("file") == os.path.abspath(path)
                   for e in entries.values()):
                out.append(os.path.join(root, name))
    return out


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
    os.makedirs(out_dir, exist_ok=True)
    ids = sorted(demo_lib.DEMO_NAMES) if demo else sorted(models)
    rows = []
    bar = tqdm(ids, desc="encode", unit="obj", disable=not progress, file=sys.stderr)
    for obj_id in bar:
        out = output_path(out_dir, obj_id)
        if not force and _existing_matches(out, bits, seed, None if demo else models[obj_id]):
            rows.append({"obj_id": obj_id, "status": "skipped (exists)", "path": out})
            continue
        users = labels_using(out) if force and os.path.exists(out) else []
        if users:
            raise ValueError(
                f"{out}: --force refused: the labels in {', '.join(users)} were "
                "rendered from it (and runs trained on them keep a copy); encode into another "
                "--out, or delete those labels first")
        bar.set_postfix_str(f"obj {obj_id}")
        t0 = time.perf_counter()
        mesh = demo_lib.demo_mesh(obj_id) if demo else meshes.load_mesh(models[obj_id])
        if not demo:
            meshes.check_size(mesh, _info_diameter(models[obj_id], obj_id))
        enc = encoding.encode_mesh(mesh, bits=bits, seed=seed)
        if not demo:
            enc = dataclasses.replace(enc, source_sha256=file_sha256(models[obj_id]))
        encoding.save(enc, out)
        sizes = np.bincount(enc.vertex_codes, minlength=enc.num_classes)
        rows.append({
            "obj_id": obj_id, "status": "encoded", "path": out,
            "vertices_before": enc.source_vertices, "vertices_after": int(enc.vertices.shape[0]),
            "faces_after": int(enc.faces.shape[0]), "subdivisions": enc.subdivisions,
            "group_size": (int(sizes.min()), int(sizes.max())),
            "dropped_vertices": mesh.dropped_vertices,
            "seconds": time.perf_counter() - t0,
        })
    return rows

"""Surface-encoding speed: upsample + hierarchical balanced 2-means + tables, per object.

    python benchmarks/bench_encode.py [--bits 16] [--repeats 3]

Encodes the real LM-O meshes in ../shared/data (skipped with a message when absent) and the
built-in demo objects, and prints one Markdown table row per mesh (median of --repeats runs).
"""

import argparse
import os
import pathlib
import platform
import statistics
import time

import numpy as np

from zebrajax.surface import demo
from zebrajax.surface import encoding
from zebrajax.surface import meshes

LMO_MODELS = pathlib.Path(__file__).resolve().parents[1].parent / "shared/data/lmo-6D_Pose-yufu-wang/lmo/models"


def _time(fn, repeats):
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--bits", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    cases = []
    if LMO_MODELS.is_dir():
        for name in ("obj_000008.ply", "obj_000001.ply", "obj_000012.ply"):
            cases.append((f"LM-O {name}", lambda n=name: meshes.load_mesh(LMO_MODELS / n)))
    else:
        print(f"shared LM-O subset not found at {LMO_MODELS}; skipping the real meshes")
    for obj_id, name in demo.DEMO_NAMES.items():
        cases.append((f"demo {obj_id} ({name})", lambda i=obj_id: demo.demo_mesh(i)))

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"numpy {np.__version__}; d = {args.bits}; median of {args.repeats}")
    print("| mesh | vertices in | vertices upsampled | upsample s | 2-means s | total encode s |")
    print("|---|---|---|---|---|---|")
    for label, load in cases:
        mesh = load()
        (up, _), t_up = _time(lambda: meshes.upsample(mesh, 2**args.bits), args.repeats)
        _, t_km = _time(lambda: encoding.hierarchical_balanced_2means(up.vertices, args.bits, 0),
                        args.repeats)
        _, t_all = _time(lambda: encoding.encode_mesh(mesh, args.bits, 0), args.repeats)
        print(f"| {label} | {mesh.num_vertices} | {up.num_vertices} | {t_up:.2f} | {t_km:.2f} | "
              f"{t_all:.2f} |")


if __name__ == "__main__":
    main()

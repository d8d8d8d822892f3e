"""Rendering speed: code maps per second at 640x480 for a 100k-face mesh, synthetic images/s.

    python benchmarks/bench_render.py [--frames 100] [--synth-images 40]
    LP_NUM_THREADS=1 python benchmarks/bench_render.py      # one core (llvmpipe threads)

The mesh is a UV sphere squashed to an ellipsoid (~100k faces, ~160 x 128 x 96 mm) with random
16-bit face codes; each frame uses a new random rotation at 500-700 mm.  The synthetic-data row
runs ``zebrajax.synthesize`` on the demo objects (3-6 objects per image, all files written).
Prints a Markdown table.
"""

import argparse
import os
import platform
import time

import numpy as np
import trimesh

from zebrajax.rendering import renderer
from zebrajax.rendering import synthesis


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--backend", default=None)
    p.add_argument("--synth-images", type=int, default=40)
    args = p.parse_args()
    sphere = trimesh.creation.uv_sphere(radius=80.0, count=[158, 160])
    v = np.asarray(sphere.vertices) * [1.0, 0.8, 0.6]
    f = np.asarray(sphere.faces)
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 2**16, len(f))
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    r = renderer.Renderer(640, 480, backend=args.backend)
    r.add_code_model("obj", v, f, codes)
    r.add_mask_model("mask", v, f)
    poses = []
    for _ in range(args.frames):
        R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
        poses.append((R, np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(500, 700)])))
    r.render_codes("obj", *poses[0], K)  # warm-up (upload)
    r.render_depth("mask", *poses[0], K)
    rows = []
    for label, fn in (("code map + depth", lambda R, t: r.render_codes("obj", R, t, K)),
                      ("depth only (masks)", lambda R, t: r.render_depth("mask", R, t, K))):
        t0 = time.perf_counter()
        for R, t in poses:
            fn(R, t)
        dt = (time.perf_counter() - t0) / len(poses)
        rows.append((label, dt))
    r.close()
    import tempfile


    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        synthesis.synthesize(synthesis.SynthConfig.from_defaults(demo=True), tmp,
                             args.synth_images, progress=False, backend=args.backend)
        dt = (time.perf_counter() - t0) / args.synth_images
    rows.append((f"synthetic image, demo objects, all files ({args.synth_images} images, incl. setup)", dt))
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, "
          f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')}, backend "
          f"{args.backend or os.environ.get('ZEBRAJAX_GL_BACKEND', 'egl')}; {len(f)} faces, 640x480, "
          f"{args.frames} frames")
    print("| render | ms / frame | frames / s |")
    print("|---|---|---|")
    for label, dt in rows:
        print(f"| {label} | {dt * 1e3:.1f} | {1 / dt:.1f} |")


if __name__ == "__main__":
    main()

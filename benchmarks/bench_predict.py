"""Inference speed: PnP solvers on real-size correspondence sets, and predict() end to end.

    python benchmarks/bench_predict.py [--repeats 20]

Correspondences: the demo object's exact 16-bit code map at a known pose, cropped to 128x128 as
in training (3-5k mask pixels), with bit noise like a trained network's (bit j flipped with
probability min(0.3, 0.01 * 1.25**j), so low bits are noisier): ms per ROI for each solver and refinement (host call and
through the jitted pure_callback), with the pose error.  End to end: ``Predictor.predict`` with
the full-size paper network (random weights, 256x256 crops) for 1 and 4 ROIs, split into
crop + network and lookup + PnP.  Prints Markdown tables.
"""

import argparse
import os
import platform
import statistics
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from zebrajax import config
from zebrajax import predict
from zebrajax.data import crops
from zebrajax.evaluation import metrics
from zebrajax.model import network as model
from zebrajax.pose import pnp
from zebrajax.rendering import renderer
from zebrajax.surface import demo
from zebrajax.surface import encoding
from zebrajax.training import state as train_state

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
EXP = os.path.join(os.path.dirname(__file__), "..", "experiments")


def _med(fn, n):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return out, statistics.median(ts)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    enc = encoding.encode_mesh(demo.demo_mesh(1), bits=16, seed=0)
    rng = np.random.default_rng(0)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    t = np.array([10.0, -20.0, 650.0])
    with renderer.Renderer(640, 480) as r:
        r.add_code_model("o", enc.vertices, enc.faces, enc.face_codes)
        code_map, _ = r.render_codes("o", R, t, K)
    ys, xs = np.nonzero(code_map >= 0)
    box = crops.pad_box([xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()], 1.5)
    A = crops.crop_affine(box, 128, "crop_square_resize")
    c = crops.warp_labels(code_map, A, 128, fill=-1)
    flip = rng.random((128, 128, 16)) < np.minimum(0.3, 0.01 * 1.25 ** np.arange(16))
    bits = ((np.maximum(c, 0)[..., None] >> np.arange(15, -1, -1)) & 1) ^ flip
    logits = np.where(bits, 10.0, -10.0).astype(np.float32)
    mask = np.where(c >= 0, 10.0, -10.0).astype(np.float32)
    p3, p2, valid = pnp.correspondences(jnp.asarray(mask), jnp.asarray(logits),
                                        jnp.asarray(A, jnp.float32), jnp.asarray(enc.table()), 16, 2)
    v = np.asarray(valid)
    P3, P2 = np.asarray(p3)[v], np.asarray(p2)[v]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; {v.sum()} correspondences, "
          f"median of {args.repeats}")
    print("| solver | refine | host ms / ROI | jitted callback ms / ROI | inliers | rot err deg | "
          "trans err mm |")
    print("|---|---|---|---|---|---|---|")
    runs = [(name, "lm") for name in pnp.SOLVERS] + [("ransac_epnp", "sqpnp")]
    for name, refine in runs:
        cfg = pnp.SolverConfig.from_defaults(solver=name, iterations=150 if name == "ransac_epnp" else 400,
                               refine=refine)
        (Rr, tr, n, reason), t_host = _med(lambda: pnp.solve_host(P3, P2, K, cfg), args.repeats)
        f = jax.jit(lambda a, b, c_: pnp.solve_pnp(a, b, c_, jnp.asarray(K, jnp.float32), cfg))
        jax.block_until_ready(f(p3, p2, valid))
        _, t_jit = _med(lambda: jax.block_until_ready(f(p3, p2, valid)), args.repeats)
        print(f"| {name} | {refine} | {1e3 * t_host:.1f} | {1e3 * t_jit:.1f} | {n} | {metrics.re(Rr, R):.3f} | "
              f"{metrics.te(tr, t):.2f} |")

    cfg = config.load(os.path.join(EXP, "ycbv.py"))
    net = model.make_net(cfg)
    tx = train_state.make_optimizer(cfg)
    state = jax.jit(partial(train_state.create, cfg, tx=tx))(jax.random.key(0))
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    fwd = jax.jit(lambda x: net.apply(variables, model.normalize_images(x), train=False))

    def apply_fn(images, crops):
        out = fwd(images)
        return out["mask"], out["codes"]

    pred = predict.Predictor(apply_fn, enc, cfg)
    image = np.zeros((480, 640, 3), np.uint8)
    bx = [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
    print()
    print(f"end to end, full-size network (random weights), device {jax.devices()[0].device_kind}")
    print("| ROIs | total ms | ms / ROI | crop + network ms | lookup + PnP ms |")
    print("|---|---|---|---|---|")
    for n_roi in (1, 4):
        boxes = [bx] * n_roi
        pred.predict(image, K, boxes)  # compile
        tm = {}
        (_, dt) = _med(lambda: pred.predict(image, K, boxes, timings=tm), max(3, args.repeats // 5))
        print(f"| {n_roi} | {1e3 * dt:.0f} | {1e3 * dt / n_roi:.0f} | {1e3 * tm['crop_network_s']:.0f} | "
              f"{1e3 * tm['postprocess_pnp_s']:.0f} |")


if __name__ == "__main__":
    main()

"""One prepared device check (issue 37): what a GPU user of zebrajax gets, in one table.

    python benchmarks/device_check.py [--out DIR]     # on a GPU: about 5-8 minutes
    python benchmarks/device_check.py --smoke         # the same code at tiny sizes, a CPU, minutes

Rows, each measured on the default JAX device in this one process:

- **train step**: images/s of the jitted train step (network + loss with the EMA histogram +
  Adam) of the paper network (ResNet-34, 256 -> 128 px, batch 32: ``experiments/lmo.py``) and
  of the BOP'22 network (EfficientNet-B4, batch 16: ``experiments/bop22_effnet.py``), each with
  ``net.dtype`` float32 and bfloat16, on random batches; the compiled step's FLOP count (XLA's
  cost analysis) over its median time against the device's peak (MFU; the float32 peak is the
  TF32 tensor-core rate, which XLA uses for float32 convolutions at default precision); the
  compiled step's memory (arguments + temporaries, XLA's memory analysis) and the device's peak
  bytes in use so far.
- **loader**: the records loader's samples/s (LM-O's 8 + 24 batch, colour augmentation,
  zoom-in, 256 crops) with N worker processes, on demo-object scenes synthesized here, against
  what the float32 and bfloat16 paper steps consume.
- **predict**: ms per ROI of ``Predictor.predict`` with the paper network (4 ROIs of a 640x480
  image), the network then lookup + PnP, against the paper's 52 + 4 ms.
- **sanity**: a quick-start-sized training (the quick start's network, the demo scenes above)
  for 500 steps: its loss at the first and last log steps.

Data: synthetic batches and the built-in demo objects only; nothing but the working tree.
``--out DIR`` also writes ``device_check.json`` and ``device_check.md`` there.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from zebrajax import config
from zebrajax.model import losses
from zebrajax.model import network as model
from zebrajax.training import state as train_state
from zebrajax.training import step as step_lib

EXP = pathlib.Path(__file__).resolve().parents[1] / "experiments"

# Dense peak TFLOP/s per device: (bfloat16, float32 as XLA computes it on tensor cores: TF32).
PEAKS = {"H100 PCIe": (756.0, 378.0), "H100": (989.0, 494.0), "H200": (989.0, 494.0),
         "GH200": (989.0, 494.0), "B200": (2250.0, 1100.0), "A100": (312.0, 156.0),
         "L40S": (362.0, 183.0), "L4": (121.0, 60.0), "A10": (125.0, 62.5)}

FULL = {"steps": [("paper ResNet-34 256 px", "lmo.py", [], 32),
                  ("BOP'22 EfficientNet-B4 256 px", "bop22_effnet.py", [], 16)],
        "timed": 20, "loader_images": 60, "loader_batches": 20, "workers": (0, 4, 8),
        "predict_repeats": 10, "sanity_steps": 500}
# The smoke: the same code at tiny widths, with XLA's own convolutions (what a GPU runs; the CPU
# default, zebrajax.model.cpu_conv, took the tiny B4's four compiles past 5 minutes).
SMOKE = {"steps": [("paper ResNet-34 (tiny)", "lmo.py",
                    ["net.base_width=8", "net.blocks=1,1,1,1", "input_size=32",
                     "net.conv_impl=xla"], 2),
                   ("BOP'22 EfficientNet-B4 (tiny)", "bop22_effnet.py",
                    ["net.tail_stages=1", "net.base_width=8", "input_size=32",
                     "net.conv_impl=xla"], 2)],
         "timed": 2, "loader_images": 4, "loader_batches": 2, "workers": (0, 1),
         "predict_repeats": 1, "sanity_steps": 10}


def device_peak(kind: str):
    """(bfloat16, float32) peak TFLOP/s of a device kind, or None where not known (CPUs)."""
    for name, peak in PEAKS.items():  # "H100 PCIe" before "H100"
        if name.lower() in kind.lower():
            return peak
    return None


def _random_batch(rng, batch: int, size: int, bits: int) -> dict:
    s = size // 2
    return {"image": rng.integers(0, 255, (batch, size, size, 3), np.uint8),
            "mask": (rng.random((batch, s, s)) < 0.4).astype(np.float32),
            "full_mask": (rng.random((batch, s, s)) < 0.5).astype(np.float32),
            "codes": rng.integers(-1, 2**bits, (batch, s, s)).astype(np.int32)}


def _cost(compiled) -> tuple[float | None, int | None]:
    """(FLOPs, bytes of arguments + temporaries) of a compiled program, where XLA reports them."""
    flops = mem = None
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca["flops"]) if ca and "flops" in ca else None
    except Exception:  # noqa: BLE001 (not every backend reports it)
        pass
    try:
        ma = compiled.memory_analysis()
        mem = int(ma.argument_size_in_bytes + ma.temp_size_in_bytes + ma.output_size_in_bytes
                  - ma.alias_size_in_bytes)
    except Exception:  # noqa: BLE001
        pass
    return flops, mem


def _peak_bytes():
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def train_step_row(label: str, exp: str, overrides, batch: int, dtype: str, timed: int,
                   peak) -> dict:
    """One train-step row: images/s, TFLOP/s, MFU, memory."""
    cfg = config.load(str(EXP / exp), list(overrides) + [f"net.dtype={dtype}",
                                                        "backbone_weights="])
    tx = train_state.make_optimizer(cfg)
    state = train_state.create(cfg, jax.random.key(0), tx)
    b = {k: jnp.asarray(v) for k, v in _random_batch(np.random.default_rng(0), batch,
                                                      cfg.input_size, cfg.net.bits).items()}
    fn = jax.jit(partial(step_lib.train_step, net=model.make_net(cfg),
                         loss_cfg=losses.LossConfig.from_config(cfg), tx=tx, bgr=False),
                 donate_argnums=(0,))
    t0 = time.perf_counter()
    compiled = fn.lower(state, b).compile()
    compile_s = time.perf_counter() - t0
    flops, mem = _cost(compiled)
    for _ in range(2):  # warm-up
        state, metrics, _ = compiled(state, b)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(timed):
        t0 = time.perf_counter()
        state, metrics, finite = compiled(state, b)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    dt = statistics.median(times)
    tflops = flops / dt / 1e12 if flops else None
    p = None if peak is None else peak[0 if dtype == "bfloat16" else 1]
    return {"label": label, "dtype": dtype, "batch": batch, "input": cfg.input_size,
            "step_ms": 1e3 * dt, "images_per_s": batch / dt, "compile_s": compile_s,
            "tflops": tflops, "mfu": tflops / p if tflops and p else None,
            "step_bytes": mem, "peak_bytes": _peak_bytes(), "finite": bool(finite),
            "loss": float(metrics["loss"])}


def build_demo_data(root: str, images: int) -> None:
    """Demo-object scenes (640x480, LM-O-sized boxes) with 16-bit code maps, two splits."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    import bench_loader  # the loader benchmark's dataset (demo objects)

    bench_loader.build_dataset(root, images, "lmo")


def loader_rows(root: str, workers, batches: int) -> list[dict]:
    """The records loader's samples/s with each worker count (LM-O's 8 + 24 batch)."""
    from zebrajax.data import pipeline as data
    from zebrajax.data import records, transforms

    indexes = [data.index_split(root, split, 1, 0.2) for split in ("train_real", "train_pbr")]
    tr = transforms.TrainTransform.from_defaults()
    reach = records.Reach(scale=tr.zoom_scale[1] * tr.padding, shift=tr.zoom_shift)
    t0 = time.perf_counter()
    sources = [records.source(ix, reach, 16, progress=False) for ix in indexes]
    build_s = time.perf_counter() - t0
    sizes = [8, 24]
    ds = data.make_train_dataset(sources, sizes, tr, seed=0)
    rows = []
    for w in workers:
        it = data.make_train_iterator(ds, num_workers=w, prefetch=2, num_threads=1)
        for _ in range(2):
            next(it)
        t0 = time.perf_counter()
        for _ in range(batches):
            next(it)
        rate = batches * sum(sizes) / (time.perf_counter() - t0)
        del it
        rows.append({"workers": w, "samples_per_s": rate, "records_build_s": build_s})
    return rows


def predict_row(repeats: int, smoke: bool) -> dict:
    """ms per ROI of Predictor.predict with the paper network (random weights), 4 ROIs."""
    import trimesh

    from zebrajax import predict
    from zebrajax.rendering import renderer
    from zebrajax.surface import demo, encoding

    K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
    over = ["net.base_width=8", "net.blocks=1,1,1,1", "input_size=64"] if smoke else []
    cfg = config.load(str(EXP / "lmo.py"), over + ["backbone_weights="])
    enc = encoding.encode_mesh(demo.demo_mesh(1), bits=cfg.net.bits, seed=0)
    variables = model.init_variables(model.make_net(cfg), jax.random.key(0), cfg.input_size)
    pred = predict.from_variables(cfg, variables, enc, 1)
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(0).random(3))[:3, :3]
    t = np.array([10.0, -20.0, 650.0])
    with renderer.Renderer(640, 480) as r:
        r.add_code_model("o", enc.vertices, enc.faces, enc.face_codes)
        code_map, _ = r.render_codes("o", R, t, K)
    ys, xs = np.nonzero(code_map >= 0)
    box = [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
    image = np.random.default_rng(0).integers(0, 255, (480, 640, 3), np.uint8)
    boxes = np.array([box] * 4, np.float64)
    pred.predict(image, K, boxes)  # compile
    net_s, pnp_s = [], []
    for _ in range(repeats):
        tm: dict = {}
        pred.predict(image, K, boxes, timings=tm)
        net_s.append(tm["crop_network_s"])
        pnp_s.append(tm["postprocess_pnp_s"])
    return {"rois": 4, "network_ms_per_roi": 1e3 * statistics.median(net_s) / 4,
            "pnp_ms_per_roi": 1e3 * statistics.median(pnp_s) / 4}


def sanity_row(root: str, steps: int, workdir: str) -> dict:
    """The quick start's network trained ``steps`` steps on the demo scenes: its loss curve."""
    from zebrajax import train

    cfg = config.load(str(EXP / "quickstart.py"),
                      [f"dataset_root={root}", f"num_steps={steps}", "synthetic.images=0",
                       "synthetic.test_images=0", "synthetic.val_images=0", "val_every=0",
                       f"log_every={max(1, steps // 10)}", f"checkpoint_every={steps}",
                       "train_splits=train_pbr,", "split_batch=16,", "net.bits=16"])
    t0 = time.perf_counter()
    train.train_and_evaluate(cfg, workdir, progress=False)
    seconds = time.perf_counter() - t0
    rows = [json.loads(ln) for ln in
            open(os.path.join(workdir, f"obj_{cfg.objects[0]:06d}", "metrics.jsonl"))]
    losses_ = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    return {"steps": steps, "seconds": seconds, "loss": losses_}


def _fmt(x, f="{:.1f}"):
    return "-" if x is None else f.format(x)


def table(res: dict) -> str:
    dev = res["device"]
    lines = [f"device: {dev['kind']} ({dev['platform']}, {dev['count']} device(s)); jax "
             f"{res['jax']}; peak TFLOP/s bf16/fp32: {dev['peak'] or 'unknown'}", "",
             "| what | dtype | batch | step ms | images/s | vs float32 | TFLOP/s | MFU "
             "| step GiB | peak GiB | compile s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    f32 = {r["label"]: r["images_per_s"] for r in res["steps"] if r["dtype"] == "float32"}
    gib = lambda b: None if b is None else b / 2**30  # noqa: E731
    for r in res["steps"]:
        ratio = r["images_per_s"] / f32[r["label"]] if r["label"] in f32 else None
        lines.append(f"| {r['label']} | {r['dtype']} | {r['batch']} | {r['step_ms']:.1f} | "
                     f"{r['images_per_s']:.1f} | {_fmt(ratio, '{:.2f}x')} | "
                     f"{_fmt(r['tflops'])} | {_fmt(r['mfu'], '{:.1%}')} | "
                     f"{_fmt(gib(r['step_bytes']), '{:.2f}')} | "
                     f"{_fmt(gib(r['peak_bytes']), '{:.2f}')} | {r['compile_s']:.1f} |")
    first = res["steps"][0]["label"] if res["steps"] else None
    need = {r["dtype"]: r["images_per_s"] for r in res["steps"] if r["label"] == first}
    for r in res.get("loader", []):
        vs = ", ".join(f"{v / need[d]:.2f}x the {d} step's need" for d, v in
                       ((d, r["samples_per_s"]) for d in need))
        lines.append(f"| records loader, {r['workers']} workers | | 32 | | "
                     f"{r['samples_per_s']:.0f} samples/s | {vs} | | | | | |")
    p = res.get("predict")
    if p:
        lines.append(f"| predict, paper network, {p['rois']} ROIs | float32 | | | network "
                     f"{p['network_ms_per_roi']:.1f} + PnP {p['pnp_ms_per_roi']:.1f} ms/ROI "
                     "| paper: 52 + 4 ms | | | | | |")
    s = res.get("sanity")
    if s and s["loss"]:
        (s0, l0), (s1, l1) = s["loss"][0], s["loss"][-1]
        lines.append(f"| quick-start training, {s['steps']} steps | float32 | 16 | | "
                     f"loss {l0:.3f} (step {s0}) -> {l1:.3f} (step {s1}) | "
                     f"{s['seconds']:.0f} s | | | | | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="tiny sizes (a CPU in minutes)")
    p.add_argument("--out", default="", help="also write device_check.json / .md here")
    p.add_argument("--only", default="steps,loader,predict,sanity",
                   help="comma-separated sections to run")
    args = p.parse_args(argv)
    plan = SMOKE if args.smoke else FULL
    only = set(args.only.split(","))
    d = jax.devices()[0]
    peak = device_peak(d.device_kind)
    res = {"jax": jax.__version__, "smoke": args.smoke,
           "device": {"kind": d.device_kind, "platform": d.platform,
                      "count": jax.device_count(), "peak": peak}, "steps": []}
    t_all = time.perf_counter()
    if "steps" in only:
        for label, exp, over, batch in plan["steps"]:
            for dtype in ("float32", "bfloat16"):
                row = train_step_row(label, exp, over, batch, dtype, plan["timed"], peak)
                res["steps"].append(row)
                print(f"{label} {dtype}: {row['images_per_s']:.1f} images/s "
                      f"(compile {row['compile_s']:.0f} s)", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = os.path.join(tmp, "demo")
        if only & {"loader", "sanity"}:
            t0 = time.perf_counter()
            build_demo_data(root, plan["loader_images"])
            print(f"demo scenes: {time.perf_counter() - t0:.0f} s", flush=True)
        if "loader" in only:
            res["loader"] = loader_rows(root, plan["workers"], plan["loader_batches"])
        if "predict" in only:
            res["predict"] = predict_row(plan["predict_repeats"], args.smoke)
        if "sanity" in only:
            res["sanity"] = sanity_row(root, plan["sanity_steps"], os.path.join(tmp, "run"))
    res["seconds"] = time.perf_counter() - t_all
    text = table(res) + f"\n\n(all of it: {res['seconds']:.0f} s)"
    print(text)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "device_check.json"), "w") as f:
            json.dump(res, f, indent=1)
        with open(os.path.join(args.out, "device_check.md"), "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Training-loader speed at the paper's size: the decoding loader and the instance records.

    python benchmarks/bench_loader.py [--images 60] [--batches 20] [--workers 0 1 2] [--sizes lmo large]

For each object size (:data:`OBJECT_SIZES`: LM-O's real box sizes, and the synthesizer's larger
default) generates a synthetic BOP dataset of the demo objects at 640x480 in a temporary folder (two splits,
"train_real" with a third of the images and "train_pbr" with the rest, 16-bit code maps rendered
with ``render_labels``), then iterates the full training pipeline for object 1: 8 + 24 rows per
batch (LM-O's real + pbr ratio), the official colour augmentation, zoom-in, 256 crops and 128
labels, stacked batches, with each loader (``loader="decode"``: every sample decodes its JPEG,
mask and code-map PNGs; ``loader="records"``: ``zebrajax.data.records``, built once first, its
build time printed).  Every row runs ONE thread per process (``num_threads=1``), so samples/s
per core = samples/s / max(workers, 1); each is timed after 2 warm-up batches (worker start-up
excluded; printed separately).  A second table splits one sample's cost (one thread, mean over
the samples): source read, colour augmentation, zoom-in and crops.  Prints Markdown tables.
"""

import argparse
import math
import os
import platform
import shutil
import tempfile
import time

import numpy as np

from zebrajax.data import augment, records, transforms
from zebrajax.data import pipeline as data
from zebrajax.rendering import labels as labels_lib
from zebrajax.rendering import synthesis
from zebrajax.surface import folder


# Object diameter in the image / 480 px (SynthConfig min_size, max_size): "lmo" gives boxes of
# about 50-140 px, the real LM-O test boxes' 10-90 % range (53-127 px in ../shared's 10 images),
# "large" the synthesizer's default (100-260 px), where a window is most of the image.
OBJECT_SIZES = {"lmo": (0.1, 0.3), "large": (0.2, 0.55)}


def build_dataset(root: str, images: int, size: str = "large") -> None:

    lo, hi = OBJECT_SIZES[size]
    cfg = synthesis.SynthConfig.from_defaults(images_per_scene=20, demo=True,  # 640x480
                                              min_size=lo, max_size=hi)
    n_real = max(images // 3, 1)
    synthesis.synthesize(cfg, root, n_real, split="train_real", seed=1, progress=False)
    synthesis.synthesize(cfg, root, images - n_real, split="train_pbr", seed=2, progress=False)
    folder.encode_folder(folder.find_models(os.path.join(root, "models")),
                         os.path.join(root, "zebrajax_codes"), bits=16, progress=False)
    for split in ("train_real", "train_pbr"):
        labels_lib.run(root, split, progress=False)


def measure(ds, workers: int, batches: int, batch_size: int, prefetch: int) -> dict:

    t0 = time.perf_counter()
    it = data.make_train_iterator(ds, num_workers=workers, prefetch=prefetch, num_threads=1)
    for _ in range(2):  # warm-up: worker start-up, first batches
        next(it)
    t1 = time.perf_counter()
    for _ in range(batches):
        next(it)
    t2 = time.perf_counter()
    rate = batches * batch_size / (t2 - t1)
    del it
    return {"startup": t1 - t0, "rate": rate, "per_core": rate / max(workers, 1)}


def sample_costs(sources, transform, n: int) -> dict:
    """Mean ms per sample of: the source read, the colour augmentation, the zoom-in and crops."""
    t_read = t_aug = t_crop = 0.0
    k = 0
    crop_only = transforms.TrainTransform(**{**vars(transform), "augment_color": False})
    for src in sources:
        for i in range(min(n, len(src))):
            rng = np.random.default_rng([0, k])
            t0 = time.perf_counter()
            e = src[i]
            t1 = time.perf_counter()
            if not transform.color_on_device:
                e = dict(e, image=augment.color_augment(e["image"], rng, transform.color_p,
                                                        transforms.color_frame(e)))
            t2 = time.perf_counter()
            crop_only.random_map(e, rng)
            t3 = time.perf_counter()
            t_read, t_aug, t_crop, k = t_read + t1 - t0, t_aug + t2 - t1, t_crop + t3 - t2, k + 1
    return {"read": 1e3 * t_read / k, "augment": 1e3 * t_aug / k, "crop": 1e3 * t_crop / k,
            "n": k}


def run_world(root: str, args) -> dict:
    """Build (or reuse) one dataset and measure both loaders on it."""
    t = time.perf_counter()
    if not os.path.isdir(os.path.join(root, "train_pbr_codes")):
        build_dataset(root, args.images, args.size_name)
    t_build = time.perf_counter() - t
    indexes = [data.index_split(root, split, 1, 0.2) for split in ("train_real", "train_pbr")]
    tr = transforms.TrainTransform.from_defaults()
    reach = records.Reach(scale=tr.zoom_scale[1] * tr.padding, shift=tr.zoom_shift)
    for ix in indexes:
        shutil.rmtree(os.path.dirname(records.store_dir(ix, "x")), ignore_errors=True)
    t = time.perf_counter()
    rec_sources = [records.source(ix, reach, 16, progress=False) for ix in indexes]
    t_records = time.perf_counter() - t
    store_mb = sum(os.path.getsize(os.path.join(s.folder, f)) for s in rec_sources
                   for f in os.listdir(s.folder)) / 2**20
    boxes = np.concatenate([ix.bbox_visib[:, 2:].max(1) for ix in indexes])
    dev_tr = transforms.TrainTransform(**{**vars(tr), "color_on_device": True})
    paths = {"decode": ([data.BopSource(ix) for ix in indexes], tr),
             "records": (rec_sources, tr),
             "records, colour on the device (host part)": (rec_sources, dev_tr)}
    sizes = [8, 24]
    rows, costs = [], {}
    for name, (sources, transform) in paths.items():
        costs[name] = sample_costs(sources, transform, 30)
        ds = data.make_train_dataset(sources, sizes, transform, seed=0)
        for w in args.workers:
            rows.append((name, w, measure(ds, w, args.batches, sum(sizes), args.prefetch)))
    return {"rows": rows, "costs": costs, "t_build": t_build, "t_records": t_records,
            "device_ms": device_cost(ds),
            "store_mb": store_mb, "n": [len(ix) for ix in indexes],
            "box": np.percentile(boxes, [10, 50, 90])}


def device_cost(ds) -> float:
    """ms per batch of ``zebrajax.training.color.augment_batch`` on this machine's jax device
    (the last dataset's batch 0, which carries ``image_size``), median of 5 after compiling."""
    import jax

    from zebrajax.training import color

    b = ds[0]
    fn = jax.jit(color.augment_batch)
    args = (jax.random.key(0), b["image"], b["crop"], b["image_size"])
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[2]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--images", type=int, default=60)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--prefetch", type=int, default=2)
    p.add_argument("--sizes", nargs="+", default=["lmo", "large"], choices=list(OBJECT_SIZES))
    p.add_argument("--root", default=None, help="reuse / keep the dataset folders (one per size)")
    args = p.parse_args()

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            args.size_name = size
            results[size] = run_world(os.path.join(args.root or tmp, size), args)

    print(f"Datasets: {args.images} synthetic 640x480 images of the demo objects per object size; "
          f"batches of 8 + 24 rows of obj 1 (real + pbr splits), TrainTransform defaults (colour "
          f"augmentation, zoom-in, crop_square_resize 256 / 128), 16-bit code maps, one thread "
          f"per process, prefetch {args.prefetch}, {args.batches} timed batches after 2 warm-up; "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, Python "
          f"{platform.python_version()}.")
    for size, r in results.items():
        print()
        print(f"Objects '{size}': {r['n'][0]} real + {r['n'][1]} pbr samples, box side 10/50/90 % "
              f"{r['box'][0]:.0f} / {r['box'][1]:.0f} / {r['box'][2]:.0f} px (dataset built in "
              f"{r['t_build']:.0f} s); records built in {r['t_records']:.1f} s "
              f"({r['store_mb']:.1f} MB).")
        print()
        print("| loader | workers | samples / s | samples / s per core | cores for 1,000 img/s "
              "| cores for 2,000 img/s | start-up + 2 batches, s |")
        print("|---|---|---|---|---|---|---|")
        for name, w, m in r["rows"]:
            per = m["per_core"]
            print(f"| {name} | {w if w else '0 (in-process)'} | {m['rate']:.1f} | {per:.1f} "
                  f"| {math.ceil(1000 / per)} | {math.ceil(2000 / per)} | {m['startup']:.1f} |")
        print()
        print(f"The colour augmentation of one batch of 32 on the device "
              f"(`training.color.augment_batch`, here {__import__('jax').devices()[0].platform}): "
              f"{r['device_ms']:.0f} ms.")
        print()
        print("| loader | read, ms | colour augmentation, ms | zoom-in and crops, ms | total, ms "
              "| samples / s on one core |")
        print("|---|---|---|---|---|---|")
        for name, c in r["costs"].items():
            tot = c["read"] + c["augment"] + c["crop"]
            print(f"| {name} | {c['read']:.2f} | {c['augment']:.2f} | {c['crop']:.2f} "
                  f"| {tot:.2f} | {1e3 / tot:.0f} |")


if __name__ == "__main__":
    main()

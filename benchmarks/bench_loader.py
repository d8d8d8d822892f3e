"""Training-loader speed: samples/s of ``data.make_train_iterator`` for 0, 1 and 2 worker processes.

    python benchmarks/bench_loader.py [--images 60] [--batches 20] [--workers 0 1 2]

Generates a synthetic BOP dataset of the demo objects at 640x480 in a temporary folder (two splits,
"train_real" with a third of the images and "train_pbr" with the rest, code maps rendered with
``render_labels``), then iterates the full training pipeline for object 1: 8 + 24 rows per batch
(LM-O's real + pbr ratio), colour augmentation, zoom-in, 256 crops and 128 labels, stacked batches.
Each row is timed after a warm-up of 2 batches (worker start-up excluded; it is printed
separately).  Prints a Markdown table.
"""

import argparse
import os
import platform
import tempfile
import time
from zebrajax.data import pipeline as data
from zebrajax.data import transforms
from zebrajax.rendering import labels as labels_lib
from zebrajax.rendering import synthesis
from zebrajax.surface import folder


def build_dataset(root: str, images: int) -> None:

    cfg = synthesis.SynthConfig.from_defaults(images_per_scene=20, demo=True)  # 640x480
    n_real = max(images // 3, 1)
    synthesis.synthesize(cfg, root, n_real, split="train_real", seed=1, progress=False)
    synthesis.synthesize(cfg, root, images - n_real, split="train_pbr", seed=2, progress=False)
    folder.encode_folder(folder.find_models(os.path.join(root, "models")),
                         os.path.join(root, "zebrajax_codes"), bits=16, progress=False)
    for split in ("train_real", "train_pbr"):
        labels_lib.run(root, split, progress=False)


def measure(ds, workers: int, batches: int, batch_size: int, prefetch: int) -> dict:

    t0 = time.perf_counter()
    it = data.make_train_iterator(ds, num_workers=workers, prefetch=prefetch)
    for _ in range(2):  # warm-up: worker start-up, first batches
        next(it)
    t1 = time.perf_counter()
    for _ in range(batches):
        next(it)
    t2 = time.perf_counter()
    rate = batches * batch_size / (t2 - t1)
    del it
    return {"startup": t1 - t0, "rate": rate, "per_worker": rate / max(workers, 1)}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--images", type=int, default=60)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--prefetch", type=int, default=2)
    p.add_argument("--root", default=None, help="reuse / keep a dataset folder")
    args = p.parse_args()


    with tempfile.TemporaryDirectory() as tmp:
        root = args.root or tmp
        t = time.perf_counter()
        if not os.path.isdir(os.path.join(root, "train_pbr_codes")):
            build_dataset(root, args.images)
        t_build = time.perf_counter() - t
        sources = [data.BopSource(data.index_split(root, split, 1, 0.2))
                   for split in ("train_real", "train_pbr")]
        sizes = [8, 24]
        ds = data.make_train_dataset(sources, sizes, transforms.TrainTransform.from_defaults(), seed=0)
        rows = [(w, measure(ds, w, args.batches, sum(sizes), args.prefetch)) for w in args.workers]

    print(f"Dataset: {args.images} synthetic 640x480 images of the demo objects "
          f"({len(sources[0])} real + {len(sources[1])} pbr samples of obj 1; built in "
          f"{t_build:.1f} s); batches of 8 + 24, TrainTransform defaults (colour augmentation, "
          f"zoom-in, crop_square_resize 256 / 128), prefetch {args.prefetch}, "
          f"{args.batches} timed batches after 2 warm-up; {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, Python {platform.python_version()}.")
    print()
    print("| num_workers | samples / s | batches / s | samples / s per worker "
          "| start-up + 2 batches, s |")
    print("|---|---|---|---|---|")
    for w, r in rows:
        per = f"{r['per_worker']:.1f}" if w else f"{r['rate']:.1f} (in-process)"
        print(f"| {w} | {r['rate']:.1f} | {r['rate'] / sum(sizes):.2f} | {per} "
              f"| {r['startup']:.1f} |")


if __name__ == "__main__":
    main()

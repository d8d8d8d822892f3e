"""The predict command end to end on an official-layout ZebraPose checkpoint (issue 36).

    python benchmarks/predict_official.py --out runs/predict_official [--pth FILE] [--obj-id 8]

Without ``--pth``, writes an official ``BinaryCodeNet`` checkpoint (the full-size ResNet-34
network, every key and shape of ``../shared/reference/official_state_dict.tsv``) with random
weights the way the official trainer saves it (``torch.save`` of ``model_state_dict``,
``optimizer_state_dict``, ``iteration_step``, ``best_score``; needs torch), since no published
file can be downloaded here.  Then, as a user would, with the commands themselves:

1. ``python -m zebrajax.encode`` the object's mesh (16 bits; an official table
   ``Class_CorresPointXXXXXX.txt`` goes in ``--codes`` instead with a published file);
2. ``python -m zebrajax.convert --from-pytorch FILE --out OUT/run/obj_XXXXXX --codes ...``;
3. ``python -m zebrajax.predict OUT/run --images <the 10 real LM-O images> --camera
   scene_camera.json --detections <BOP'22 default detections> --out OUT/predict``;

and checks what the issue asks: the BOP toolkit's ``inout.load_bop_results`` reads the CSV, and
there is one overlay per image.  Random weights pose nothing right: this shows the path, not
accuracy (the trained runs' figures are in ``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import argparse
import glob
import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
LMO = SHARED / "data" / "lmo-6D_Pose-yufu-wang" / "lmo"
DETS = SHARED / "data" / "lmo-detections" / "maskrcnn_pbr_bop22_lmo-test_subset.json"
TOOLKIT = SHARED / "vendor" / "bop_toolkit"


def write_random_official(path: str, seed: int = 0) -> None:
    """A full-size official checkpoint with random weights, saved as the official trainer does."""
    import jax
    import numpy as np
    import torch

    from zebrajax import config
    from zebrajax.model import interop
    from zebrajax.model import network as model

    cfg = config.load(str(ROOT / "experiments" / "lmo.py"), ["backbone_weights="])
    variables = model.init_variables(model.make_net(cfg), jax.random.key(seed), cfg.input_size)
    sd = interop.to_official(variables)
    for alias, target in interop.ALIASES:  # the official files' aliased keys
        sd.update({alias + k[len(target):]: v for k, v in list(sd.items())
                   if k.startswith(target)})
    for k in [k for k in sd if k.endswith(".running_mean")]:
        sd[k[: -len("running_mean")] + "num_batches_tracked"] = np.array(0, np.int64)
    state = {k: torch.from_numpy(np.array(v, copy=True)) for k, v in sd.items()}
    torch.save({"model_state_dict": state, "optimizer_state_dict": {}, "iteration_step": 0,
                "best_score": 0.0}, path)


def run(cmd: list[str]) -> None:
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--pth", default="", help="an official checkpoint (default: random weights)")
    p.add_argument("--obj-id", type=int, default=8)
    args = p.parse_args(argv)
    for need in (LMO, DETS, TOOLKIT):
        if not need.exists():
            print(f"{need} not found: this script needs ../shared beside the checkout")
            return 2
    os.makedirs(args.out, exist_ok=True)
    py = sys.executable
    pth = args.pth or os.path.join(args.out, "official_random.pth")
    if not args.pth and not os.path.isfile(pth):
        t0 = time.perf_counter()
        write_random_official(pth)
        print(f"wrote {pth} ({os.path.getsize(pth) / 2**20:.0f} MiB, "
              f"{time.perf_counter() - t0:.0f} s)")
    name = f"obj_{args.obj_id:06d}"
    codes = os.path.join(args.out, "codes")
    run([py, "-m", "zebrajax.encode", "--models", str(LMO / "models"), "--out", codes,
         "--bits", "16", "--objects", str(args.obj_id)])
    workdir = os.path.join(args.out, "run", name)
    if not os.path.isdir(workdir):
        run([py, "-m", "zebrajax.convert", "--from-pytorch", pth, "--out", workdir,
             "--codes", os.path.join(codes, f"{name}.npz")])
    scene = LMO / "test" / "000002"
    out = os.path.join(args.out, "predict")
    t0 = time.perf_counter()
    run([py, "-m", "zebrajax.predict", os.path.join(args.out, "run"), "--images",
         str(scene / "rgb"), "--camera", str(scene / "scene_camera.json"), "--detections",
         str(DETS), "--out", out])
    seconds = time.perf_counter() - t0
    sys.path.insert(0, str(TOOLKIT))
    from bop_toolkit_lib import inout

    ests = inout.load_bop_results(os.path.join(out, "poses.csv"))
    images = sorted(glob.glob(str(scene / "rgb" / "*.png")))
    overlays = sorted(glob.glob(os.path.join(out, "overlays", "*.png")))
    print("| images | overlays | CSV rows read by the BOP toolkit | objects | predict s |")
    print("|---|---|---|---|---|")
    print(f"| {len(images)} | {len(overlays)} | {len(ests)} | "
          f"{sorted({e['obj_id'] for e in ests})} | {seconds:.0f} |")
    return 0 if len(overlays) == len(images) else 1


if __name__ == "__main__":
    sys.exit(main())

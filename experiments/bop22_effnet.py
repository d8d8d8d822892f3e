"""The official BOP'22 configs (``config/config_BOP_effnet/*``, the ZebraPoseSAT-EffnetB4 entry):
EfficientNet-B4 encoder, one network per object, for the seven BOP core datasets.

    python -m zebrajax.train experiments/bop22_effnet.py --config-arg lmo --workdir runs/lmo_b4 \\
        dataset_root=/data/bop/lmo
    python -m zebrajax.train experiments/bop22_effnet.py --config-arg ycbv --workdir runs/ycbv_b4 \\
        dataset_root=/data/bop/ycbv objects=2,15
    python -m zebrajax.evaluate experiments/bop22_effnet.py --config-arg lmo --workdir runs/lmo_b4 \\
        dataset_root=/data/bop/lmo --detections challenge2022-524061_lmo-test.json

``arg``: lmo (default), ycbv, tless, tudl, icbin, itodd, hb.  The official settings:
``efficientnet_key = b4`` (``net.encoder = "efficientnet_b4"``: torchvision's B4 ``features[0:4]``
from ``efficientnet_b4_rwightman-7eb33cd5.pth``, stages 4-7 rebuilt at stride 1, 1x1 to 448, ASPP,
skip decoder), batch 16, 600k iterations, Adam 2e-4 fixed, 256 -> 128 square crops
(``crop_square_resize``), padding 1.5 with the dynamic zoom-in, the official colour augmentation
(salt-and-pepper and motion blur included), 16-bit codes, histogram-weighted BCE.  Training data:
pbr only for LM-O, IC-BIN, ITODD and HB; real + pbr at a pbr share of 0.75 (4 + 12) for YCB-V,
TUD-L and T-LESS (``train_primesense`` is T-LESS's real split).  The entry's "SAT" networks
(symmetric objects) were trained on symmetry-aware labels: add ``symmetry_aware_labels=true``
for those.  Test: the BOP'22 default detections (CosyPose Mask R-CNN,
``challenge2022-524061_*`` from pbr, ``challenge2022-642947_*`` from synt+real).
"""

import os

from zebrajax import config
from zebrajax.formats import bop

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))

REAL_SPLIT = {"ycbv": "train_real", "tudl": "train_real", "tless": "train_primesense"}
DATASETS = ("lmo", "ycbv", "tless", "tudl", "icbin", "itodd", "hb")


def get_config(arg=None):
    dataset = arg or "lmo"
    if dataset not in DATASETS:
        raise ValueError(f"experiments/bop22_effnet.py: arg must be one of {DATASETS}, got {arg!r}")
    info = bop.DATASETS[dataset]
    c = presets.paper(dataset, info.obj_ids)
    c.name = f"{dataset}_bop22_effnet_b4"
    c.net.encoder = "efficientnet_b4"
    c.net.tail = "new"
    c.crop_method = "crop_square_resize"
    c.padding = 1.5
    c.num_steps = 600_000
    c.test_split = info.test_split
    if dataset in REAL_SPLIT:
        c.train_splits = (REAL_SPLIT[dataset], "train_pbr")
        c.split_batch = (4, 12)  # pbr share 0.75 of 16
    else:
        c.train_splits = ("train_pbr",)
        c.split_batch = (16,)
    return c

"""LM-O, the paper's configuration (ZebraPose, CVPR 2022, Table 3: 76.9 % mean ADD(-S)).

    python -m zebrajax.train experiments/lmo.py --workdir runs/lmo dataset_root=/data/bop/lmo
    python -m zebrajax.train experiments/lmo.py --config-arg bop --workdir runs/lmo_bop \\
        dataset_root=/data/bop/lmo   # the BOP-challenge variant

One network per object (8 objects, 380k steps each, batch 32 = 8 train_real + 24 train_pbr,
Adam 2e-4 fixed, 256 -> 128, 16-bit codes, histogram-weighted BCE with s = 3, c = 0.51).
LM-O has no real training split in BOP: ``train_real`` must hold the LM real images of the 8
objects in BOP layout (as the paper). ``arg="bop"``: pbr only, square crops
(``config_BOP/lmo``).
"""

import os

from zebrajax import config
from zebrajax.formats import bop

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))


def get_config(arg=None):
    c = presets.paper("lmo", bop.DATASETS["lmo"].obj_ids)
    c.split_batch = (8, 24)  # second_dataset_ratio 0.75
    if arg == "bop":
        c.train_splits = ("train_pbr",)
        c.split_batch = (32,)
        c.crop_method = "crop_square_resize"
    elif arg not in (None, "paper"):
        raise ValueError(f"experiments/lmo.py: arg must be 'paper' or 'bop', got {arg!r}")
    return c

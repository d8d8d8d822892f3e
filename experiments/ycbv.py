"""YCB-V, the paper's configuration (ZebraPose, CVPR 2022, Table 4: 80.5 % ADD(-S), 85.3 AUC).

    python -m zebrajax.train experiments/ycbv.py --workdir runs/ycbv dataset_root=/data/bop/ycbv
    python -m zebrajax.train experiments/ycbv.py objects=2,15      # a subset of the 21 objects

One network per object (21 objects, 380k steps each, batch 32 = 4 train_real + 28 train_pbr,
Adam 2e-4 fixed, 256 -> 128, 16-bit codes, histogram-weighted BCE with s = 3, c = 0.51).
``arg="bop"``: square crops (``config_BOP/ycbv``). ADD(-S) uses the paper's symmetric list
(13, 16, 19, 20, 21; see zebrajax.formats.bop.DATASETS).
"""

import os

from zebrajax import config
from zebrajax.formats import bop

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))


def get_config(arg=None):
    c = presets.paper("ycbv", bop.DATASETS["ycbv"].obj_ids)
    c.split_batch = (4, 28)  # second_dataset_ratio 0.875
    if arg == "bop":
        c.crop_method = "crop_square_resize"
    elif arg not in (None, "paper"):
        raise ValueError(f"experiments/ycbv.py: arg must be 'paper' or 'bop', got {arg!r}")
    return c

"""The code-length claim with seeds (issue 25; the paper's Fig. 4b): ADD(-S) from the first j
bits of one trained network (the prefix tables, no retraining), at 3 seeds.

    python -m zebrajax.sweep experiments/study_bits.py                      # CPU, ~45 min
    python -m zebrajax.sweep experiments/study_bits.py --config-arg paper \\
        dataset_root=BOP/lmo --detections lmo_faster_rcnn.json               # a GPU's job

The paper (LM-O, ResNet-34, 16 bits): ADD(-S) rises with the bits used and is flat from about
10.  The CPU study trains the quick start's network with 12-bit codes (the quick start has 8; its
32x32 output cells hold few pixels of the finest groups) and reads it with 2-12 bits.
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))

SWEEP_EVAL = {"solvers": ("ransac_epnp",), "bits_used": tuple(range(2, 17)),
              "seeds": presets.STUDY_SEEDS}


def get_config(arg=None):
    c = presets.study("study_bits", arg)
    if arg is None:
        c.net.bits = 12
        c.codes_dir = "{dataset_root}/zebrajax_codes_12"
        c.labels_suffix = "_codes12"
    return c


def sweep(arg=None):
    yield {"name": f"bits-{16 if arg == 'paper' else 12}"}

"""The radix claim with seeds (issue 25; the paper's Table 1): radix 2, 4, 16, 256 at equal
capacity (the CPU study: 2^8 = 4^4 = 16^2 = 256^1; the paper: 2^16 = 4^8 = 16^4 = 256^2), CE loss
for radix > 2, no hierarchical weighting, RANSAC/EPnP and GC-RANSAC (our stand-in for
Progressive-X), at 3 seeds, paired by seed against radix 2.

    python -m zebrajax.sweep experiments/study_radix.py                     # CPU, ~110 min
    python -m zebrajax.sweep experiments/study_radix.py --config-arg paper \\
        dataset_root=BOP/lmo --detections lmo_faster_rcnn.json               # a GPU's job

The paper: 73.06 / 72.94 / 73.04 / 73.25 % ADD(-S) with RANSAC/PnP (no radix clearly better) and
75.23 / 74.59 / 74.98 / 74.52 with Progressive-X (radix 2 slightly better).
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))

SWEEP_EVAL = {"solvers": ("ransac_epnp", "gc_ransac"), "seeds": presets.STUDY_SEEDS}


def get_config(arg=None):
    c = presets.study("study_radix", arg)
    c.loss.hist_weighting = False  # the radix study weights every digit alike
    return c


def sweep(arg=None):
    for radix in (2, 4, 16, 256):
        yield {"name": f"radix-{radix}", "net.radix": radix}

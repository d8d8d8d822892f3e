"""Radix ablation (the paper's Table 1): radix 2 / 4 / 16 / 256 with 16 / 8 / 4 / 2 digits of the
same 16-bit codes, histogram weighting off (BCE for r = 2, cross-entropy per digit otherwise).

    # the paper's: LM-O, 380k steps per point, Faster R-CNN detections, two solvers
    python -m zebrajax.sweep experiments/ablation_radix.py --workdir runs/ablation_radix \\
        dataset_root=/data/bop/lmo --detections detections/lmo_faster_rcnn.json
    # CPU-sized (the quick-start object and data, 8-bit codes so radix 256 is one digit): minutes
    python -m zebrajax.sweep experiments/ablation_radix.py --config-arg cpu

Rows of the result table: radix; columns: solver (RANSAC/EPnP and GC-RANSAC, our stand-in for
Progressive-X).  Re-running resumes; evaluations run over the trained points without retraining.
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))

SWEEP_EVAL = {"solvers": ("ransac_epnp", "gc_ransac")}


def get_config(arg=None):
    c = presets.ablation("ablation_radix", arg)
    c.loss.hist_weighting = False  # the radix study weights every digit alike (w = 1)
    return c


def sweep(arg=None):
    for radix in (2, 4, 16, 256):
        yield {"net.radix": radix}

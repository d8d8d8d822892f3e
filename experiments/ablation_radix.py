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

SWEEP_EVAL = {"solvers": ("ransac_epnp", "gc_ransac")}


def get_config(arg=None):
    if arg == "cpu":
        here = os.path.dirname(os.path.abspath(__file__))
        c = config.load_module(os.path.join(here, "quickstart.py")).get_config()
        c.name = "ablation_radix_cpu"
        c.num_steps = 300
        c.checkpoint_every = 100
        c.val_every = 0
    elif arg in (None, "paper"):
        here = os.path.dirname(os.path.abspath(__file__))
        c = config.load_module(os.path.join(here, "lmo.py")).get_config()
        c.name = "ablation_radix"
    else:
        raise ValueError(f"experiments/ablation_radix.py: arg must be 'paper' or 'cpu', got {arg!r}")
    c.loss.hist_weighting = False  # the radix study uses w = 1 (§7.4 of the reference)
    return c


def sweep(arg=None):
    for radix in (2, 4, 16, 256):
        yield {"net.radix": radix}

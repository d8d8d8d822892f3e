"""The hierarchical-loss claim with seeds (issue 25; the paper's Table 2): the histogram-weighted
BCE against plain BCE (every bit weighted alike), at 3 seeds, paired by seed.

    python -m zebrajax.sweep experiments/study_hier.py                      # CPU, ~60 min
    python -m zebrajax.sweep experiments/study_hier.py --config-arg paper \\
        dataset_root=BOP/lmo --detections lmo_faster_rcnn.json               # a GPU's job

The paper: the hierarchical loss gains of the order of a point of ADD(-S).  The sweep's paired
difference (plain BCE minus hierarchical, the seeds both have) answers it: "holds" where its
95 % interval lies below 0.
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))

SWEEP_EVAL = {"solvers": ("ransac_epnp",), "seeds": presets.STUDY_SEEDS}


def get_config(arg=None):
    return presets.study("study_hier", arg)


def sweep(arg=None):
    yield {"name": "hier", "loss.hist_weighting": True}
    yield {"name": "bce", "loss.hist_weighting": False}

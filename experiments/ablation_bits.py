"""Code-length and hierarchical-loss ablation (the paper's Table 2 and Fig. 4b/4c): the
histogram-weighted ("hierarchical") BCE on and off, at several code lengths d, then ADD(-S) with
only the first j bits (inference-time truncation via the prefix tables, no retraining).

    python -m zebrajax.sweep experiments/ablation_bits.py --workdir runs/ablation_bits \\
        dataset_root=/data/bop/lmo --detections detections/lmo_faster_rcnn.json
    python -m zebrajax.sweep experiments/ablation_bits.py --config-arg cpu      # CPU-sized

Each code length has its own encodings and code maps (``codes_dir``, ``labels_suffix``), made
before training by zebrajax.data.prepare.
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))

PAPER_BITS = (8, 12, 16)
CPU_BITS = (6, 8)


def get_config(arg=None):
    return presets.ablation("ablation_bits", arg)


def sweep(arg=None):
    for bits in (CPU_BITS if arg == "cpu" else PAPER_BITS):
        for hier in (True, False):
            yield {"name": f"bits-{bits}_{'hier' if hier else 'bce'}",
                   "net.bits": bits, "loss.hist_weighting": hier,
                   # under the effective dataset_root (a command-line dataset_root=... too)
                   "codes_dir": f"{{dataset_root}}/zebrajax_codes_{bits}",
                   "labels_suffix": f"_codes{bits}"}


SWEEP_EVAL = {"solvers": ("ransac_epnp",),
              "bits_used": (2, 4, 6, 8, 10, 12, 14, 16)}

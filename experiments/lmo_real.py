"""LM-O from its CAD models alone, on a 2-core CPU: all 8 objects, posed in real photos.

    python -m zebrajax.train experiments/lmo_real.py --workdir runs/lmo_real \\
        synthetic.models=BOP/lmo/models
    # the real LM-O test images, with the BOP'22 default (CosyPose Mask R-CNN, pbr) detections:
    python -m zebrajax.evaluate experiments/lmo_real.py --workdir runs/lmo_real \\
        dataset_root=BOP/lmo --detections maskrcnn_pbr_bop22_lmo-test.json
    # the held-out synthetic scenes (the same synthesizer, another seed):
    python -m zebrajax.evaluate experiments/lmo_real.py --workdir runs/lmo_real

No real image is used for training or for choosing any setting.  The synthesizer draws
table-top scenes (``zebrajax.rendering.scenes``): 5-8 of the 8 LM-O objects standing on a
textured table, seen from 500-1,300 mm at 10-85 deg elevation (the ranges of the BOP LM dataset
card), up to 6 random textured primitives around them and 2 in front of them, point lights of
random colour temperature, random materials, and camera effects (white balance, exposure, blur,
noise, JPEG).  Training adds the official colour augmentation and dynamic zoom-in.  One small
network for all 8 objects (``objects_per_network="all"``: width 16, one block per stage, 80x80
crops, 8-bit codes, a head per object), 16,000 steps, the budget of 8 per-object networks of
2,000 steps; the shared network won at a fifth of that budget (issue 22, benchmarks/RESULTS.md:
mask IoU 0.76 against 0.70 on held-out synthetic scenes, no mask collapse).  The time budget
(90 minutes of synthesis, labels and training on the 2-core VM) sets the image count and the
steps.  ``objects_per_network=one num_steps=2000`` is the per-object recipe of issue 15.  The mask
loss is binary cross-entropy (``loss.mask_loss="bce"``), not the official L1 on the sigmoid,
whose gradient vanishes on an empty predicted mask: with L1 the driller's mask collapsed to empty
by step 60 and stayed so (issue 23, ``benchmarks/mask_collapse.py``), with BCE it comes back by
itself, so no restart guard is needed.  Poses: RANSAC/EPnP with a 2-output-cell threshold and an
SQPnP refinement (chosen on the quick start's synthetic validation splits).
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))


def get_config(arg=None):
    c = presets.cpu_synthetic("lmo_real", "runs/lmo_real_data")
    c.dataset = "lmo"
    c.objects = (1, 5, 6, 8, 9, 10, 11, 12)
    presets.table_top(c, os.path.join(os.environ.get("ZEBRAJAX_BOP_ROOT", "bop"), "lmo", "models"))
    c.synthetic.images = 1800
    c.synthetic.test_images = 100  # held-out synthetic scenes, for the synthetic-vs-real diagnostics
    c.input_size = 80
    c.padding = 1.5  # the official padding and zoom-in (real detections are not GT boxes)
    c.net.bits = 8
    c.net.decoder_width = 32
    c.loader_cache_mb = 4096
    c.loss.masked_mean = True
    c.loss.mask_loss = "bce"  # no fixed point at an empty mask (the L1 loss has one)
    c.optim.learning_rate = 2e-3
    c.optim.schedule = "cosine"
    c.optim.warmup_steps = 50
    c.objects_per_network = "all"
    c.num_steps = 16_000  # = 8 objects x 2,000 steps of a per-object network
    c.checkpoint_every = 1000
    c.log_every = 100
    c.pnp.threshold = 2.0
    c.pnp.threshold_units = "output"
    c.pnp.refine = "sqpnp"
    return c

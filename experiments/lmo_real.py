"""LM-O from its CAD models alone, on a 2-core CPU: all 8 objects, posed in real photos.

    pip install -e '.[lite0]'   # the ImageNet EfficientNet-Lite0 weights
    python -m zebrajax.train experiments/lmo_real.py --workdir runs/lmo_real \\
        synthetic.models=BOP/lmo/models
    # the real LM-O test images, with the BOP'22 default (CosyPose Mask R-CNN, pbr) detections:
    python -m zebrajax.evaluate experiments/lmo_real.py --workdir runs/lmo_real \\
        dataset_root=BOP/lmo --detections maskrcnn_pbr_bop22_lmo-test.json
    # the held-out synthetic scenes (the same synthesizer, another seed):
    python -m zebrajax.evaluate experiments/lmo_real.py --workdir runs/lmo_real

No real image is used for training.  The synthesizer draws table-top scenes
(``zebrajax.rendering.scenes``): 5-8 of the 8 LM-O objects standing on a textured table, seen
from 500-1,300 mm at 10-85 deg elevation (the ranges of the BOP LM dataset card), up to 6 random
textured primitives around them and 2 in front of them, point lights of random colour
temperature, random materials, and camera effects (white balance, exposure, blur, noise, JPEG).
Training adds the official colour augmentation and dynamic zoom-in.  Photo textures
(``synthetic.backgrounds=skimage``) were measured at this recipe's 1,000 steps per object and
bought nothing (issue 35: 5.8 % against 6.0 % synthetic, 1 of 77 real targets either way), and
64-pixel crops cost the small objects (the ape's ceiling 66 -> 46 %), so neither is applied.

The network (issue 23, ``benchmarks/RESULTS.md``): EfficientNet-Lite0 from its ImageNet weights
(``backbone_weights="package"``, the ``zebrajax[lite0]`` extra), the stem and stages 1-5 (the two
widest tail stages cut: half the step time), ASPP 64, decoder 32, 80x80 crops, 8-bit codes, one
network per object (``objects_per_network="one"``), 1,750 steps each, Adam 1e-3 cosine for all
layers, and the BCE mask loss (the official L1 one has a fixed point at an empty mask:
``benchmarks/mask_collapse.py``).  One network per object against one shared network for the 8
(``objects_per_network=all num_steps=8000``, the same 1,000 steps per object and step time):
held-out synthetic ADD(-S) 6.0 % against 3.3 %, AR_MSPD 0.372 against 0.239; on the 10 real
images with detections AR_MSPD 0.357 against 0.251 and ADD(-S) 1.2 % against 3.9 % (1 target
against 3 of 77: not told apart).  The shared network gives slightly better real masks (IoU 0.69
against 0.65).  The 10 real images of ``../shared`` served as a small validation set in choosing
the encoder, its learning rate and this per-object choice (with the synthetic split).
``net.encoder=resnet34 backbone_weights='' net.base_width=16 net.blocks=1,1,1,1
optim.learning_rate=2e-3 num_steps=2000`` is the random-init recipe of issue 15.  Poses:
RANSAC/EPnP with a 2-output-cell threshold and an SQPnP refinement (chosen on the quick start's
synthetic validation splits).

Measured end to end (2026-12-23, 2 cores, nothing else running): synthesis 10.3 min, labels
4.5 min, 8 x 1,750 steps in 15.1-16.9 min each, 144 min in all against a scaled budget of 152
(issue 35 spent the hour the 1,000-step recipe left on steps); 14.2 % ADD(-S) on the held-out
synthetic scenes (6.0 % at 1,000 steps), 6.5 % / 5.1 % on the 77 real targets of ``../shared``
with detections / ground-truth boxes (1.2 % / 3.8 % at 1,000; benchmarks/RESULTS.md).  The
comparisons above were measured at 1,000 steps per object.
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
    c.net.encoder = "efficientnet_lite0"
    c.net.tail_stages = 2
    c.backbone_weights = "package"
    c.net.bits = 8
    c.net.decoder_width = 32
    c.loader_cache_mb = 4096
    c.loss.masked_mean = True
    c.loss.mask_loss = "bce"  # no fixed point at an empty mask (the L1 loss has one)
    c.optim.learning_rate = 1e-3
    c.optim.schedule = "cosine"
    c.optim.warmup_steps = 50
    c.objects_per_network = "one"
    c.num_steps = 1_750  # per object: the budget's spare hour spent on steps (issue 35)
    c.checkpoint_every = 500
    c.log_every = 100
    c.pnp.threshold = 2.0
    c.pnp.threshold_units = "output"
    c.pnp.refine = "sqpnp"
    return c

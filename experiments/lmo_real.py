"""LM-O from its CAD models alone, on a 2-core CPU: all 8 objects, posed in real photos.

    pip install -e '.[lite0]'         # the ImageNet EfficientNet-Lite0 weights
    apt-get install ufoai-textures    # 1,075 generic photos (336 MB; see below)
    python -m zebrajax.train experiments/lmo_real.py --workdir runs/lmo_real \\
        synthetic.models=BOP/lmo/models
    # the real LM-O test images, with the BOP'22 default (CosyPose Mask R-CNN, pbr) detections:
    python -m zebrajax.evaluate experiments/lmo_real.py --workdir runs/lmo_real \\
        dataset_root=BOP/lmo --detections maskrcnn_pbr_bop22_lmo-test.json \\
        --out runs/lmo_real/eval_real
    # the held-out synthetic scenes (the same synthesizer, another seed):
    python -m zebrajax.evaluate experiments/lmo_real.py --workdir runs/lmo_real

No real image is used for training.  The synthesizer draws table-top scenes
(``zebrajax.rendering.scenes``, ``presets.table_top``): 5-8 of the 8 LM-O objects standing on a
table, seen from 500-1,300 mm at 10-85 deg elevation (the ranges of the BOP LM dataset card), up
to 6 random primitives around them and 2 in front of them, point lights of random colour
temperature, random materials, and camera effects (white balance, exposure, blur, noise, JPEG).
Issue 44 added, each chosen on the 50 real validation images ``lmo-real-val50`` with the driller
(``lmo_real_one.py``, one A/B arm at a time): the objects' colours decoded from sRGB before
shading (a renderer fix); ``synthetic.camera_exposure`` (automatic exposure and white balance on
the lights); and Debian's ``ufoai-textures`` photos (1,075 photographic textures, none showing an
LM-O object; GPL-2+, GPL-2, public domain, Expat and CC-BY(-SA) 3.0 files) on the table, walls
and distractors (``synthetic.backgrounds``) and behind half the training crops
(``train_backgrounds``, ``train_background_p``: GDRNPP's background replacement).  Without root,
``synthetic.backgrounds=skimage train_backgrounds=skimage`` (pip) or a folder of photos takes
their place.  Training adds the official colour augmentation and dynamic zoom-in; 64-pixel crops
cost the small objects (the ape's ceiling 66 -> 46 %), so the crops are 80 px.

The network (issue 23, ``benchmarks/RESULTS.md``): EfficientNet-Lite0 from its ImageNet weights
(``backbone_weights="package"``, the ``zebrajax[lite0]`` extra), the stem and stages 1-5 (the two
widest tail stages cut: half the step time), ASPP 64, decoder 32, 80x80 crops, 8-bit codes, one
network per object (``objects_per_network="one"``), 1,750 steps each, Adam 1e-3 cosine for all
layers, and the BCE mask loss (the official L1 one has a fixed point at an empty mask:
``benchmarks/mask_collapse.py``).  One network per object against one shared network for the 8
(``objects_per_network=all num_steps=8000``, the same 1,000 steps per object and step time,
before issue 44): held-out synthetic ADD(-S) 6.0 % against 3.3 %, AR_MSPD 0.372 against 0.239;
on the 10 real images with detections AR_MSPD 0.357 against 0.251 and ADD(-S) 1.2 % against
3.9 % (1 target against 3 of 77: not told apart).  The 10 real images of ``../shared`` served as
a small validation set in choosing the encoder, its learning rate and this per-object choice
(with the synthetic split).  ``net.encoder=resnet34 backbone_weights='' net.base_width=16
net.blocks=1,1,1,1 optim.learning_rate=2e-3 num_steps=2000`` is the random-init recipe of issue
15.  Poses: RANSAC/EPnP with a 2-output-cell threshold and an SQPnP refinement (chosen on the
quick start's synthetic validation splits).

Measured end to end (2026-12-24, 2 cores, nothing else running; the quick start's training took
3 min 31 s there, 0.82x the reference's 4 min 17 s, so the 90-minute budget is 74 min): the
train command 68 min 7 s (synthesis 4 min, labels 1 min 35 s, 8 x 1,750 steps in 7 min 15 s -
9 min 23 s each).  On the 364 targets of ``lmo-real-val50`` with the BOP'22 detections: ADD(-S)
5.7 % (mean over the objects; 19 of the 364 targets), AR_MSSD 0.129, AR_MSPD 0.473; on the
held-out synthetic scenes 18.5 %, AR_MSPD 0.595 (14.2 % and 0.536 before issue 44).  The goal,
20 % of the real targets, is not reached: 1,750 steps per object lies where the driller's own
curve stands at 2-8 % real (1,000-2,000 steps; ``lmo_real_one.py``: 22 % at 12,000).  See
``benchmarks/RESULTS.md`` ("Back to eight" in issue 44's section) for the curve per object.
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
    c.checkpoint_every = 250
    c.keep_checkpoints = 100  # every 250 steps per object: the learning curve
    c.log_every = 100
    c.pnp.threshold = 2.0
    c.pnp.threshold_units = "output"
    c.pnp.refine = "sqpnp"
    return c

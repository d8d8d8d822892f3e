"""CPU-sized quick start: synthetic scenes of a built-in demo object, trained in minutes.

    python -m zebrajax.train experiments/quickstart.py
    python -m zebrajax.evaluate experiments/quickstart.py --workdir runs/quickstart

Synthesizes training and held-out scenes of the (textured) demo objects (zebrajax.surface.demo), upright,
seen from above and close up (35-60 % of the image height), into runs/quickstart_data_v5,
encodes object 1 (8-bit codes), renders its code maps, and trains a small network (width 16, one
block per stage, a width-32 decoder, 64x64 crops, Adam 2e-3 with cosine decay) on the CPU.
Training crops: a narrower dynamic zoom-in than the official one.  Poses: RANSAC/EPnP with a
2-cell threshold and an SQPnP refinement (zebrajax.pose.pnp).  600 held-out test images (~590
instances) keep the printed recall within about +-2 points.
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))


def get_config(arg=None):
    c = presets.cpu_synthetic("quickstart", "runs/quickstart_data_v5")
    c.dataset = "demo"
    c.objects = (1,)
    c.synthetic.demo = True
    c.synthetic.images = 600
    c.synthetic.test_images = 600  # ~590 instances: +-2 points (200 images: +-3.5)
    c.synthetic.width = 320
    c.synthetic.height = 240
    c.synthetic.min_objects = 2
    c.synthetic.max_objects = 4
    c.synthetic.workers = 2  # rendering processes; the images do not depend on it
    c.synthetic.views = "upper"  # upright objects seen from above (train and held-out alike)
    # Close-ups: at a fixed crop size the pose error grows with distance (depth is read from
    # the object's image size), and the 32x32 output resolves the codes no better than that.
    c.synthetic.min_size = 0.35
    c.synthetic.max_size = 0.6
    c.input_size = 64
    c.padding = 1.1  # the object fills more of the 32x32 output (measured: 15 -> 17.5 % ADD(-S))
    # The official zoom-in (scale U[0.75, 1.25], shift +-25 %) assumes padding 1.5; at 1.1 it cuts
    # the object out of most crops.  Crops of 0.99-1.27 x the box, shifted +-10 %, stay near the
    # evaluation crop (measured on a validation split: 50.5 -> 57.9 % ADD(-S)).
    c.zoom_scale = (0.9, 1.15)
    c.zoom_shift = 0.1
    c.net.bits = 8
    # The two upsampling blocks at 1/4 and 1/2 resolution took 65 % of the FLOPs and most of the
    # backward time at the paper's 4 x width; at width 32 a step is 2.2x faster (benchmarks/).
    c.net.decoder_width = 32
    # The held-out scenes come from the same synthesizer, so the reference's heavy colour
    # augmentation only slows learning here (measured: 5 % -> 10 % ADD(-S) without it, together
    # with the masked mean of the code loss).
    c.augment_color = False
    # The ~560 training samples decoded once (~390 MB) instead of ~70 times each: the loader's
    # decoding took ~15 % of the 2 cores from the training step.
    c.loader_cache_mb = 1024
    c.loss.masked_mean = True
    c.optim.learning_rate = 2e-3
    c.optim.schedule = "cosine"
    c.optim.warmup_steps = 50
    c.num_steps = 2500
    # One output cell covers 3-5 image px here (the paper: 1-2), so the inlier threshold is in
    # cells, and the SQPnP refinement removes the LM fit's depth bias (measured on a validation
    # split: ADD(-S) 31.6 % -> 54.7 % for the same network; benchmarks/RESULTS.md).  Threshold
    # 2 cells: the best of 1.5-3 on two validation splits (773 instances) for two networks.
    c.pnp.threshold = 2.0
    c.pnp.threshold_units = "output"
    c.pnp.refine = "sqpnp"
    return c

"""CPU-sized quick start: synthetic scenes of a built-in demo object, trained in minutes.

    python -m zebrajax.train experiments/quickstart.py
    python -m zebrajax.evaluate experiments/quickstart.py --workdir runs/quickstart

Synthesizes training and held-out scenes of the (textured) demo objects (zebrajax.demo), upright,
seen from above and close up (35-60 % of the image height), into runs/quickstart_data_v4,
encodes object 1 (8-bit codes), renders its code maps, and trains a small network (width 16, one
block per stage, 64x64 crops, Adam 2e-3 with cosine decay) on the CPU.
"""

from zebrajax import config


def get_config(arg=None):
    c = config.cpu_synthetic("quickstart", "runs/quickstart_data_v4")
    c.dataset = "demo"
    c.objects = (1,)
    c.synthetic.demo = True
    c.synthetic.images = 600
    c.synthetic.test_images = 40
    c.synthetic.width = 320
    c.synthetic.height = 240
    c.synthetic.min_objects = 2
    c.synthetic.max_objects = 4
    c.synthetic.views = "upper"  # upright objects seen from above (train and held-out alike)
    # Close-ups: at a fixed crop size the pose error grows with distance (depth is read from
    # the object's image size), and the 32x32 output resolves the codes no better than that.
    c.synthetic.min_size = 0.35
    c.synthetic.max_size = 0.6
    c.input_size = 64
    c.padding = 1.1  # the object fills more of the 32x32 output (measured: 15 -> 17.5 % ADD(-S))
    c.net.bits = 8
    # The held-out scenes come from the same synthesizer, so the reference's heavy colour
    # augmentation only slows learning here (measured: 5 % -> 10 % ADD(-S) without it, together
    # with the masked mean of the code loss).
    c.augment_color = False
    c.loss.masked_mean = True
    c.optim.learning_rate = 2e-3
    c.optim.schedule = "cosine"
    c.optim.warmup_steps = 50
    c.num_steps = 1200
    return c

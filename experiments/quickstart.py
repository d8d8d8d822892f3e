"""CPU-sized quick start: synthetic scenes of a built-in demo object, trained in minutes.

    python -m zebrajax.train experiments/quickstart.py

Synthesizes training and held-out scenes of the demo objects (zebrajax.demo), upright and seen
from above, into runs/quickstart_data_v2, encodes object 1 (8-bit codes), renders its code maps,
and trains a small network (width 16, one block per stage, 64x64 crops) on the CPU.
"""

from zebrajax import config


def get_config(arg=None):
    c = config.cpu_synthetic("quickstart", "runs/quickstart_data_v2")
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
    c.input_size = 64
    c.net.bits = 8
    # The held-out scenes come from the same synthesizer, so the reference's heavy colour
    # augmentation only slows learning here (measured: 5 % -> 10 % ADD(-S) without it, together
    # with the masked mean of the code loss).
    c.augment_color = False
    c.loss.masked_mean = True
    c.num_steps = 1200
    return c

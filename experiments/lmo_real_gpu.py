"""The LM-O synthetic-scenes recipe at GPU scale: the paper's network on zebrajax's table-top scenes.

    apt-get install ufoai-textures    # the table-top scenes' photos (336 MB)
    python -m zebrajax.train experiments/lmo_real_gpu.py --workdir runs/lmo_real_gpu \\
        synthetic.models=BOP/lmo/models
    python -m zebrajax.evaluate experiments/lmo_real_gpu.py --workdir runs/lmo_real_gpu \\
        dataset_root=BOP/lmo --detections maskrcnn_pbr_bop22_lmo-test.json

The scenes of experiments/lmo_real.py (``presets.table_top``, with issue 44's camera exposure
and ufoai photos, behind half the training crops too), 20,000 of them, fed to the
full-size network (ResNet-34 from ImageNet, 256x256 crops, 16-bit codes, batch 32 of one
synthetic split, the paper's Adam 2e-4) for the paper's 380k steps per object; poses by the
official RANSAC/EPnP path; the BCE mask loss of ``lmo_real.py`` (the official L1 one can
collapse to an empty mask, issue 23).  Synthesis takes about an hour with 8 rendering processes.
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))


def get_config(arg=None):
    c = presets.paper("lmo", (1, 5, 6, 8, 9, 10, 11, 12))
    c.name = "lmo_real_gpu"
    c.dataset_root = "runs/lmo_real_gpu_data"
    presets.table_top(c, os.path.join(os.environ.get("ZEBRAJAX_BOP_ROOT", "bop"), "lmo", "models"))
    c.synthetic.images = 20_000
    c.synthetic.test_images = 500
    c.synthetic.workers = 8
    c.train_splits = ("train_pbr",)
    c.split_batch = (32,)
    c.crop_method = "crop_square_resize"
    c.loss.mask_loss = "bce"
    return c

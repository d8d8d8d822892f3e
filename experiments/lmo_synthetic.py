"""CPU-budget LM-O: train on zebrajax-synthesized scenes of the real LM-O meshes.

    python -m zebrajax.train experiments/lmo_synthetic.py synthetic.models=BOP/lmo/models
    # held-out synthetic scenes:
    python -m zebrajax.evaluate experiments/lmo_synthetic.py --workdir runs/lmo_synthetic
    # the real LM-O test images with real detections (a copy of BOP's lmo, or the 10-image subset):
    python -m zebrajax.evaluate experiments/lmo_synthetic.py --workdir runs/lmo_synthetic \\
        dataset_root=BOP/lmo --detections lmo-detections/maskrcnn_pbr_bop22_lmo-test_subset.json \\
        --out runs/lmo_synthetic/eval_real

No BOP images are needed for training: scenes of all 8 LM-O objects (so they occlude each other)
are synthesized from the meshes, and one network is trained for the driller (obj 8) at CPU size.
This measures the pipeline on a CPU, not the paper's accuracy (that needs train_pbr / train_real
and 380k full-size steps on a GPU).
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))


def get_config(arg=None):
    c = presets.cpu_synthetic("lmo_synthetic", "runs/lmo_synthetic_data")
    c.dataset = "lmo"
    c.objects = (8,)
    c.synthetic.models = os.path.join(os.environ.get("ZEBRAJAX_BOP_ROOT", "bop"), "lmo", "models")
    c.synthetic.images = 800
    c.synthetic.test_images = 60
    c.input_size = 96
    c.net.bits = 10
    c.num_steps = 1500
    return c

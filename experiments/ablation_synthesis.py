"""What each synthesis choice of experiments/lmo_real.py is worth, at a smaller scale.

    for v in full no_props no_camera before; do
      python -m zebrajax.train experiments/ablation_synthesis.py --config-arg $v \\
          --workdir runs/abl_synth_$v synthetic.models=BOP/lmo/models
      python -m zebrajax.evaluate experiments/ablation_synthesis.py --config-arg $v \\
          --workdir runs/abl_synth_$v dataset_root=BOP/lmo                  # GT boxes
    done

Each variant synthesizes its own 600 scenes (``runs/abl_synth_{variant}_data``) and trains four
LM-O objects (can, driller, duck, holepuncher) for 700 steps with the network and training of
lmo_real.py.  The variants (``--config-arg``):

- ``full``: lmo_real.py's synthesis (table-top scenes, distractors, occluders, random
  materials, camera effects);
- ``no_props``: the table-top scenes without distractors and occluders;
- ``no_camera``: without random materials and camera effects (mild noise only);
- ``before``: the synthesizer before table-top scenes (objects upright in front of a
  procedural background at 0.2-0.55 of the image height, no props, no camera effects).

The configuration of lmo_real.py was fixed before these were run; they report, they do not
choose.  The real images give few instances per object: read the pixel-level diagnostics (mask
IoU and bit errors with ground-truth boxes) beside the recall.
"""

import os

from zebrajax import config

presets = config.import_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets.py"))
VARIANTS = ("full", "no_props", "no_camera", "before")


def get_config(arg=None):
    arg = arg or "full"
    if arg not in VARIANTS:
        raise ValueError(f"experiments/ablation_synthesis.py: arg must be one of {VARIANTS}, got {arg!r}")
    c = presets.sibling("lmo_real.py").get_config()
    c.name = f"abl_synth_{arg}"
    c.dataset_root = f"runs/abl_synth_{arg}_data"
    c.objects = (5, 8, 9, 12)
    # The network these were measured with (issue 15; lmo_real.py has moved on since): one per
    # object, width-16 ResNet from random weights, the official L1 mask loss, Adam 2e-3.
    c.objects_per_network = "one"
    c.net.encoder, c.backbone_weights, c.net.tail_stages = "resnet34", "", 4
    c.loss.mask_loss = "l1"
    c.optim.learning_rate = 2e-3
    c.synthetic.images = 600
    c.synthetic.test_images = 0
    c.num_steps = 700
    c.checkpoint_every = 350
    s = c.synthetic
    # and the synthesis they were measured with: before issue 44's camera exposure and photos
    s.camera_exposure = False
    s.backgrounds = ""
    c.train_backgrounds, c.train_background_p = "", 0.0
    if arg == "no_props":
        s.distractors = s.occluders = 0
    elif arg == "no_camera":
        s.random_materials = s.camera_effects = False
    elif arg == "before":
        s.views = "upper"
        s.distractors = s.occluders = 0
        s.random_materials = s.camera_effects = False
    return c

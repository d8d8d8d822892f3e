"""Presets shared by the experiment files (import with ``config.import_file``, next to them).

- :func:`paper`: the paper configs (the official ``config_paper/*``): real + pbr batches,
  ``crop_resize``, 380k steps, data under ``$ZEBRAJAX_BOP_ROOT/{dataset}`` (default ``bop/``);
  the experiment files set the dataset's batch split.
- :func:`cpu_synthetic`: CPU-sized training on synthesized scenes: a width-16 network with one
  block per stage, batch 16 of one pbr-style split, Adam 1e-3, frequent logs and checkpoints.
"""

import os

from zebrajax import config


def paper(dataset: str, objects):
    c = config.base()
    c.name = dataset
    c.dataset = dataset
    c.dataset_root = os.path.join(os.environ.get("ZEBRAJAX_BOP_ROOT", "bop"), dataset)
    c.objects = tuple(objects)
    c.train_splits = ("train_real", "train_pbr")
    c.crop_method = "crop_resize"
    c.num_steps = 380_000
    c.num_workers = 8
    # The official code always starts stem, layer1 and layer2 from torchvision's ImageNet
    # ResNet-34 (downloaded once and checked: zebrajax.model.weights).
    c.backbone_weights = "torchvision"
    return c


def cpu_synthetic(name: str, dataset_root: str):
    c = config.base()
    c.name = name
    c.dataset_root = dataset_root
    c.train_splits = ("train_pbr",)
    c.split_batch = (16,)
    c.net.base_width = 16
    c.net.blocks = (1, 1, 1, 1)
    c.optim.learning_rate = 1e-3
    c.num_workers = 1
    c.log_every = 25
    c.checkpoint_every = 250
    return c


def sibling(name: str):
    """Another experiment file of this folder, as a module (its ``get_config``)."""
    return config.load_module(os.path.join(os.path.dirname(os.path.abspath(__file__)), name))


def ablation(name: str, arg):
    """The base of an ablation sweep: ``arg="cpu"`` the quick start's object and data for 300
    steps (minutes), ``None``/``"paper"`` the paper's LM-O config."""
    if arg == "cpu":
        c = sibling("quickstart.py").get_config()
        c.name = f"{name}_cpu"
        c.num_steps = 300
        c.checkpoint_every = 100
        c.val_every = 0
    elif arg in (None, "paper"):
        c = sibling("lmo.py").get_config()
        c.name = name
    else:
        raise ValueError(f"experiments/{name}.py: arg must be 'paper' or 'cpu', got {arg!r}")
    return c


STUDY_SEEDS = (0, 1, 2)  # every point of a study at these seeds (data, initialisation, batches)


def study(name: str, arg):
    """The base of a seeded study (issue 25): ``arg=None`` the quick start's world and budget
    (demo objects, 2,500 steps; each seed synthesizes its own scenes into
    ``runs/study_data_seed{s}``), ``"paper"`` the paper's LM-O config (ResNet-34, 256 px, 380k
    steps: a GPU's job)."""
    if arg is None:
        c = sibling("quickstart.py").get_config()
        c.name = f"{name}"
        c.dataset_root = "runs/study_data"
        c.val_every = 0
    elif arg == "paper":
        c = sibling("lmo.py").get_config()
        c.name = f"{name}_paper"
    else:
        raise ValueError(f"experiments/{name}.py: arg must be None (CPU study) or 'paper', "
                         f"got {arg!r}")
    return c


def table_top(c, models: str):
    """The synthesis that transfers to real photos (issue 15): table-top scenes of all the
    dataset's objects with distractors, occluders, random materials and camera effects, the
    official colour augmentation at training time; and issue 44's wins (chosen on lmo-real-val50
    with lmo_real_one.py's driller arms): automatic exposure and white balance on the lights, and
    Debian's ufoai-textures photos (``apt-get install ufoai-textures``) for the table, walls and
    distractors and, at p 0.5, for the background of the training crops."""
    s = c.synthetic
    s.models = models
    s.views = "table"
    s.min_objects = 5
    s.max_objects = 8
    s.distance = (500.0, 1300.0)  # the BOP LM card: test objects at 346-1,500 mm
    s.elevation = (10.0, 85.0)  # and elevation 0-90 deg
    s.distractors = 6
    s.occluders = 2
    s.random_materials = True
    s.camera_effects = True
    s.workers = 2
    s.camera_exposure = True
    s.backgrounds = "ufoai"
    c.train_backgrounds = "ufoai"
    c.train_background_p = 0.5
    c.augment_color = True
    return c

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

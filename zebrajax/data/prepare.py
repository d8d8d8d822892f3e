"""Make a dataset ready for training: synthesize (optional), encode the models, render labels.

Every step is resumable and skips finished work, so ``train`` calls :func:`prepare` on every
start: a fresh machine builds what is missing, a resumed run checks and moves on.
"""

from __future__ import annotations

import os

from zebrajax import config
from zebrajax.rendering import labels as labels_lib
from zebrajax.rendering import synthesis
from zebrajax.surface import folder


def codes_dir(cfg) -> str:
    """The encodings folder: ``cfg.codes_dir`` with ``{dataset_root}`` replaced by the config's
    (effective) dataset root, or ``{dataset_root}/zebrajax_codes``."""
    if not cfg.codes_dir:
        return os.path.join(cfg.dataset_root, "zebrajax_codes")
    return cfg.codes_dir.replace("{dataset_root}", cfg.dataset_root)


def labels_dir(cfg, split: str) -> str:
    sym = "_sym" if cfg.symmetry_aware_labels else ""
    return os.path.join(cfg.dataset_root, f"{split}{cfg.labels_suffix}{sym}")


def synthesize_if_asked(cfg, progress: bool = True) -> None:
    """Synthesize the ``synthetic`` section's training, held-out and validation images."""
    s = synthesis.SynthConfig.from_config(cfg)
    if s.images <= 0 and s.test_images <= 0 and s.val_images <= 0:
        return
    if s.val_images > 0 and not cfg.val_split:
        raise ValueError("synthetic.val_images > 0 needs val_split (the split to write them to)")
    if not s.demo and not s.models:
        raise ValueError("synthetic.images > 0 needs synthetic.models (a BOP models folder) or "
                         "synthetic.demo=True")
    seed0 = config.data_seed(cfg)
    for split, n, seed in ((cfg.train_splits[0], s.images, seed0),
                           (cfg.test_split, s.test_images, seed0 + 10_000),
                           (cfg.val_split, s.val_images, seed0 + 20_000)):
        if n > 0:
            synthesis.synthesize(s, cfg.dataset_root, n, split=split, seed=seed, progress=progress)


def check_inputs(cfg) -> None:
    """The local inputs training reads, checked before any download or long work, so the first
    error names the real problem: the dataset folder, its models (or synthetic.models) and the
    training splits that nothing will synthesize."""
    s = synthesis.SynthConfig.from_config(cfg)
    if s.images > 0 or s.test_images > 0 or s.val_images > 0:
        if not s.demo and s.models and not os.path.isdir(s.models):
            raise FileNotFoundError(f"synthetic.models: BOP models folder not found: {s.models}")
        return  # the dataset folder is written by the synthesizer
    root = cfg.dataset_root
    if not root:
        raise ValueError("dataset_root is empty: set dataset_root=<BOP dataset folder>")
    if not os.path.isdir(root):
        raise FileNotFoundError(f"dataset_root not found: {root}")
    models_dir = os.path.join(root, "models")
    if cfg.prepare_labels and not os.path.isdir(models_dir):
        raise FileNotFoundError(f"expected BOP models folder not found: {models_dir}")
    for split, n in zip(cfg.train_splits, cfg.split_batch):
        if n > 0 and not os.path.isdir(os.path.join(root, split)):
            raise FileNotFoundError(f"training split not found: {os.path.join(root, split)} "
                                    f"(train_splits {tuple(cfg.train_splits)}, split_batch "
                                    f"{tuple(cfg.split_batch)}: a split with batch 0 is not read)")


def prepare(cfg, progress: bool = True) -> None:
    """Synthesize (if configured), encode every object, render the training splits' labels."""
    synthesize_if_asked(cfg, progress)
    if not cfg.prepare_labels:
        return
    models_dir = os.path.join(cfg.dataset_root, "models")
    models = folder.find_models(models_dir)
    missing = [o for o in cfg.objects if o not in models]
    if missing:
        raise FileNotFoundError(f"{models_dir}: no model for obj ids {missing}")
    wanted = {o: models[o] for o in cfg.objects}
    folder.encode_folder(wanted, codes_dir(cfg), bits=cfg.net.bits, seed=config.data_seed(cfg),
                         progress=progress)
    for split, n in zip(cfg.train_splits, cfg.split_batch):
        if n > 0:
            if not os.path.isdir(os.path.join(cfg.dataset_root, split)):
                raise FileNotFoundError(
                    f"training split not found: {os.path.join(cfg.dataset_root, split)}")
            labels_lib.run(cfg.dataset_root, split, codes_dir(cfg), labels_dir(cfg, split),
                           objects=set(cfg.objects), workers=cfg.synthetic.workers,
                           progress=progress, symmetry_aware=cfg.symmetry_aware_labels)

"""Make a dataset ready for training: synthesize (optional), encode the models, render labels.

Every step is resumable and skips finished work, so ``train`` calls :func:`prepare` on every
start: a fresh machine builds what is missing, a resumed run checks and moves on.
"""

from __future__ import annotations

import os



def codes_dir(cfg) -> str:
    return cfg.codes_dir or os.path.join(cfg.dataset_root, "zebrajax_codes")


def labels_dir(cfg, split: str) -> str:
    return os.path.join(cfg.dataset_root, f"{split}{cfg.labels_suffix}")


def synthesize_if_asked(cfg, progress: bool = True) -> None:
    from zebrajax import synthesize

    s = cfg.synthetic
    if s.images <= 0 and s.test_images <= 0 and s.val_images <= 0:
        return
    if s.val_images > 0 and not cfg.val_split:
        raise ValueError("synthetic.val_images > 0 needs val_split (the split to write them to)")
    if not s.demo and not s.models:
        raise ValueError("synthetic.images > 0 needs synthetic.models (a BOP models folder) or "
                         "synthetic.demo=True")
    scfg = synthesize.SynthConfig(
        width=s.width, height=s.height, min_objects=s.min_objects, max_objects=s.max_objects,
        views=s.views, min_size=s.min_size, max_size=s.max_size,
        background_dir=s.backgrounds,
        K=(572.4114 * s.width / 640, 0.0, s.width / 2, 0.0, 573.57043 * s.width / 640,
           s.height / 2, 0.0, 0.0, 1.0))
    models = None if s.demo else s.models
    for split, n, seed in ((cfg.train_splits[0], s.images, cfg.seed),
                           (cfg.test_split, s.test_images, cfg.seed + 10_000),
                           (cfg.val_split, s.val_images, cfg.seed + 20_000)):
        if n > 0:
            synthesize.synthesize(models, cfg.dataset_root, n, split=split, seed=seed, cfg=scfg,
                                  workers=s.workers, demo=s.demo, progress=progress)


def prepare(cfg, progress: bool = True) -> None:
    """Synthesize (if configured), encode every object, render the training splits' labels."""
    from zebrajax import encode, render_labels

    synthesize_if_asked(cfg, progress)
    if not cfg.prepare_labels:
        return
    models_dir = os.path.join(cfg.dataset_root, "models")
    models = encode.find_models(models_dir)
    missing = [o for o in cfg.objects if o not in models]
    if missing:
        raise FileNotFoundError(f"{models_dir}: no model for obj ids {missing}")
    wanted = {o: models[o] for o in cfg.objects}
    encode.encode_folder(wanted, codes_dir(cfg), bits=cfg.net.bits, seed=cfg.seed, progress=progress)
    for split, n in zip(cfg.train_splits, cfg.split_batch):
        if n > 0:
            if not os.path.isdir(os.path.join(cfg.dataset_root, split)):
                raise FileNotFoundError(
                    f"training split not found: {os.path.join(cfg.dataset_root, split)}")
            render_labels.run(cfg.dataset_root, split, codes_dir(cfg), labels_dir(cfg, split),
                              objects=set(cfg.objects), progress=progress)

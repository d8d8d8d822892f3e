"""Small synthetic BOP datasets shared by the test modules."""

from zebrajax import encode, render_labels, synthesize
from tests.test_synthesize import CFG


def synthetic_dataset(root, images: int, seed: int, labels: bool = True):
    """``images`` demo-object images at 320x240 (CFG) in ``root``, encoded with 10-bit codes,
    with the train_pbr code maps rendered when ``labels``."""
    synthesize.synthesize(None, str(root), images, seed=seed, cfg=CFG, demo=True, progress=False)
    encode.encode_folder(encode.find_models(str(root / "models")), str(root / "zebrajax_codes"),
                         bits=10, progress=False)
    if labels:
        render_labels.run(str(root), "train_pbr", progress=False)
    return root

"""Small synthetic BOP datasets shared by the test modules."""

from zebrajax.rendering import labels as labels_lib
from zebrajax.rendering import synthesis
from zebrajax.surface import folder
from tests.test_synthesize import CFG


def synthetic_dataset(root, images: int, seed: int, labels: bool = True):
    """``images`` demo-object images at 320x240 (CFG) in ``root``, encoded with 10-bit codes,
    with the train_pbr code maps rendered when ``labels``."""
    synthesis.synthesize(CFG, str(root), images, seed=seed, progress=False)
    folder.encode_folder(folder.find_models(str(root / "models")), str(root / "zebrajax_codes"),
                         bits=10, progress=False)
    if labels:
        labels_lib.run(str(root), "train_pbr", progress=False)
    return root

"""Small synthetic BOP datasets shared by the test modules."""

import importlib.util
import pathlib
import socket
import subprocess
import sys

import numpy as np

from zebrajax import storage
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


def random_batch(batch: int, size: int, bits: int, seed: int = 0) -> dict:
    """A training batch of random images, masks and codes at input ``size`` (output size / 2)."""
    rng = np.random.default_rng(seed)
    s = size // 2
    return {"image": rng.integers(0, 255, (batch, size, size, 3), np.uint8),
            "mask": (rng.random((batch, s, s)) < 0.4).astype(np.float32),
            "full_mask": (rng.random((batch, s, s)) < 0.5).astype(np.float32),
            "codes": rng.integers(-1, 2**bits, (batch, s, s)).astype(np.int32)}


BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """``benchmarks/{name}.py`` as a module (the folder is not a package)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def dead_pid() -> int:
    """The pid of a process that has exited (a writer killed before the test looks)."""
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                              capture_output=True, text=True, check=True).stdout)


def temporary_beside(target: pathlib.Path, pid: int, tag: str = "x1y2") -> pathlib.Path:
    """The path of a temporary of ``target`` as process ``pid`` of this host names it
    (``.{name}.{host}.{pid}.{random}.zjtmp``, spelled out here, not taken from storage)."""
    host = socket.gethostname().replace(".", "_")
    return target.parent / f".{target.name}.{host}.{pid}.{tag}{storage.TMP_SUFFIX}"


"""Shared fixtures: paths to the real data subsets in ../shared/data (skipped when absent); one
persistent JAX compilation cache for the whole test run.

The cache lives in a temporary folder made for this run (removed at its end), so every run starts
cold and no test depends on an earlier run; within the run, a program compiled by one test (or by
the subprocesses of the SIGKILL tests, which inherit the folder through the environment) is read
back instead of compiled again by the next. XLA:CPU takes 5-20 s to compile a small network's
train step, which is most of a short training test's time. A folder set by the user in
``JAX_COMPILATION_CACHE_DIR`` is used as it is and kept.
"""

import os
import pathlib
import shutil
import tempfile

import pytest

_OWNER = "ZEBRAJAX_TEST_JAX_CACHE_OWNER"  # pid of the process that made (and removes) the folder
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="zebrajax-test-jax-cache-")
    os.environ[_OWNER] = str(os.getpid())
# Cache every compile over 0.2 s (the default, 1 s, leaves out most of the suite's small steps).
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")


def pytest_unconfigure(config):
    if os.environ.get(_OWNER) == str(os.getpid()):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(os.environ.get("ZEBRAJAX_SHARED_DATA", ROOT.parent / "shared" / "data"))
LMO_ROOT = SHARED_DATA / "lmo-6D_Pose-yufu-wang" / "lmo"
LMO_DETECTIONS = SHARED_DATA / "lmo-detections"
YCBV_ROOT = SHARED_DATA / "ycbv-happypose-tests" / "ycbv"
BOP_TOOLKIT = SHARED_DATA.parent / "vendor" / "bop_toolkit"


@pytest.fixture(scope="session")
def lmo_root() -> pathlib.Path:
    if not (LMO_ROOT / "models" / "models_info.json").is_file():
        pytest.skip(f"shared LM-O subset not found at {LMO_ROOT}; skipping")
    return LMO_ROOT


@pytest.fixture(scope="session")
def ycbv_root() -> pathlib.Path:
    if not (YCBV_ROOT / "models").is_dir():
        pytest.skip(f"shared YCB-V meshes not found at {YCBV_ROOT}; skipping")
    return YCBV_ROOT


@pytest.fixture(scope="session")
def bop_toolkit():
    """The BOP toolkit's own modules (``../shared/vendor/bop_toolkit``, MIT), put on sys.path:
    (pose_error, pose_matching, score, misc)."""
    if not (BOP_TOOLKIT / "bop_toolkit_lib" / "pose_matching.py").is_file():
        pytest.skip(f"the BOP toolkit's code not found at {BOP_TOOLKIT}; skipping")
    import sys

    if str(BOP_TOOLKIT) not in sys.path:
        sys.path.insert(0, str(BOP_TOOLKIT))
    from bop_toolkit_lib import misc, pose_error, pose_matching, score

    return pose_error, pose_matching, score, misc

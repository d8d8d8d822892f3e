"""Shared fixtures: paths to the real data subsets in ../shared/data (skipped when absent)."""

import os
import pathlib

import pytest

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

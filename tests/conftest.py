"""Shared fixtures: paths to the real data subsets in ../shared/data (skipped when absent)."""

import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(os.environ.get("ZEBRAJAX_SHARED_DATA", ROOT.parent / "shared" / "data"))
LMO_ROOT = SHARED_DATA / "lmo-6D_Pose-yufu-wang" / "lmo"
LMO_DETECTIONS = SHARED_DATA / "lmo-detections"
YCBV_ROOT = SHARED_DATA / "ycbv-happypose-tests" / "ycbv"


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

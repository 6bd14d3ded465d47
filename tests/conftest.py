"""Shared fixtures: the shipped sample, the shared data (skipped with a reason when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "hololens-000"
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def sample_dir() -> Path:
    return SAMPLE


@pytest.fixture(scope="session")
def hololens_dir() -> Path:
    path = SHARED_DATA / "hololens-000"
    if not (path / "images").is_dir():
        pytest.skip(f"shared data not present at {path} (the full hololens-000 walk)")
    return path


@pytest.fixture(scope="session")
def kitti_dir() -> Path:
    path = SHARED_DATA / "kitti00"
    if not (path / "images").is_dir():
        pytest.skip(f"shared data not present at {path} (kitti00)")
    return path

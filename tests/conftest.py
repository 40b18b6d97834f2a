"""Shared fixtures: a small synthetic dataset generated once per test session, and the real Occ3D frame."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_LABELS = REPO.parent / "shared" / "data" / "occ3d-real" / "labels.npz"
REAL_TOKEN = "29796060110c4163b07f06eff4af0753"

# Strict: a bad Rerun logging call raises (the product logs nothing Rerun would reject).
os.environ["RERUN_STRICT"] = "1"  # a bad logging call fails the test instead of a warning


@pytest.fixture(scope="session")
def real_labels_path() -> Path:
    if not REAL_LABELS.is_file():
        pytest.skip("the real Occ3D frame is not here (expected ../shared/data/occ3d-real/labels.npz beside the repository)")
    return REAL_LABELS


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """2 scenes x 3 keyframes in the nuScenes + Occ3D layout (one of them a night scene)."""
    from occmodel.data.synth import generate

    out = tmp_path_factory.mktemp("synth") / "data"
    generate(out, scenes=2, frames=3, seed=7, progress=False)
    return out

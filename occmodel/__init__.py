"""occmodel: readers of nuScenes/Occ3D, a synthetic dataset in their layout, a bundled
sparse-convolution occupancy model (after Sze & Kunze), its training, metrics and benchmarks.

The public names (docs/api.md) are importable from here; they load on first use, so
``import occmodel`` stays cheap (torch is imported only when the model is)."""

from __future__ import annotations

import importlib
from pathlib import Path

__version__ = "0.1.0"

BUNDLED_CHECKPOINT: Path = Path(__file__).resolve().parent / "checkpoints" / "default.safetensors"

_LAZY = {
    "NuScenes": ("occmodel.data.nuscenes", "NuScenes"),
    "Predictor": ("occmodel.model.predictor", "Predictor"),
    "CLASS_NAMES": ("occmodel.classes", "CLASS_NAMES"),
    "PALETTE": ("occmodel.classes", "PALETTE"),
}

__all__ = ["BUNDLED_CHECKPOINT", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'occmodel' has no attribute {name!r}")

"""Checkpoints: weights as ``NAME.safetensors`` + ``NAME.json`` beside it (grid, classes, class weights,
architecture, training command and data summary). Both are written through ``occmodel.runtime.atomic``."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from occmodel.runtime import atomic

from occmodel import geometry
from occmodel.classes import CLASS_NAMES
from occmodel.model.network import ModelConfig, OccupancyNet

FORMAT = "occmodel-checkpoint-v1"
from occmodel import BUNDLED_CHECKPOINT as BUNDLED


# the config fields that shape tensors; the others (loss kind, lambda) may differ: fine-tuning with another loss
SHAPE_KEYS = ("in_channels", "enc_channels", "sem_channels", "max_z_stride", "use_se", "bottleneck_dilation",
              "image_features")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not match the configuration asked for."""


def paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, config) paths for ``path`` given as NAME, NAME.safetensors or NAME.json."""
    p = Path(path)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_with(path, lambda tmp: write(str(tmp)))


def grid_info() -> dict:
    return {
        "shape": list(geometry.GRID_SHAPE),
        "voxel_size": geometry.VOXEL_SIZE,
        "min": [float(v) for v in geometry.GRID_MIN],
    }


def save(path: str | Path, model: OccupancyNet, class_weights=None, training: dict | None = None) -> Path:
    """Write weights + config; returns the weights path."""
    wpath, cpath = paths(path)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {
        "format": FORMAT,
        "grid": grid_info(),
        "classes": list(CLASS_NAMES),
        "model": model.cfg.to_dict(),
        "class_weights": [float(w) for w in class_weights] if class_weights is not None else None,
        "training": training or {},
    }
    _atomic_write(wpath, lambda tmp: save_file(state, tmp, metadata={"format": FORMAT}))
    _atomic_write(cpath, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2)))
    return wpath


def read_config(path: str | Path) -> dict:
    """The JSON config of a checkpoint; raises CheckpointError naming the file."""
    wpath, cpath = paths(path)
    if not cpath.is_file():
        raise CheckpointError(f"checkpoint config {cpath} not found (expected beside {wpath.name})")
    try:
        meta = json.loads(cpath.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint config {cpath} is not valid JSON ({e})") from None
    except OSError as e:
        raise CheckpointError(f"checkpoint config {cpath} cannot be read ({e.strerror or e})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{cpath} is not an occmodel checkpoint config (a JSON {type(meta).__name__}, "
                              "expected an object with format, grid, classes and model)")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{cpath} is not an occmodel checkpoint config (format {meta.get('format')!r})")
    if meta.get("grid") != grid_info():
        raise CheckpointError(f"{cpath} was trained on grid {meta.get('grid')}, this occmodel uses {grid_info()}")
    if meta.get("classes") != list(CLASS_NAMES):
        raise CheckpointError(f"{cpath} has classes {meta.get('classes')}, expected the 18 Occ3D classes")
    if not isinstance(meta.get("model"), dict):
        raise CheckpointError(f"{cpath} has no model architecture (key 'model' is "
                              f"{'missing' if 'model' not in meta else type(meta['model']).__name__}); "
                              "write checkpoints with occmodel train")
    return meta


def config_differences(have: dict, want: dict) -> list[str]:
    """Human-readable differences between two model config dicts."""
    out = []
    for k in sorted(set(have) | set(want)):
        if have.get(k) != want.get(k):
            out.append(f"checkpoint has {k} {have.get(k)!r}, config asks {want.get(k)!r}")
    return out


def load_weights(model: OccupancyNet, path: str | Path, meta: dict | None = None) -> None:
    """Load a checkpoint's weights into ``model``; a config or tensor mismatch raises CheckpointError
    naming what differs."""
    wpath, _ = paths(path)
    meta = meta or read_config(path)
    have, want = meta["model"], model.cfg.to_dict()
    hard = config_differences({k: have.get(k) for k in SHAPE_KEYS}, {k: want.get(k) for k in SHAPE_KEYS})
    if hard:
        raise CheckpointError(f"{wpath}: " + "; ".join(hard))
    if not wpath.is_file():
        raise CheckpointError(f"checkpoint weights {wpath} not found")
    try:
        state = load_file(str(wpath))
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"checkpoint weights {wpath} cannot be read ({e})") from None
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)}, model {tuple(own[k].shape)}"
              for k in own if k in state and state[k].shape != own[k].shape]
    if missing or extra or shapes:
        parts = []
        if missing:
            parts.append(f"missing tensors {missing[:5]}{'...' if len(missing) > 5 else ''}")
        if extra:
            parts.append(f"unexpected tensors {extra[:5]}{'...' if len(extra) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:5]))
        raise CheckpointError(f"{wpath} does not fit the model: " + "; ".join(parts))
    model.load_state_dict(state)


def load(path: str | Path | None = None, device: str | torch.device = "cpu") -> tuple[OccupancyNet, dict]:
    """Build the network a checkpoint describes and load its weights (``None`` = the bundled one)."""
    path = BUNDLED if path is None else Path(path)
    meta = read_config(path)
    try:
        cfg = ModelConfig.from_dict(meta["model"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{paths(path)[1]}: bad model config ({e})") from None
    model = OccupancyNet(cfg)
    load_weights(model, path, meta)
    return model.to(device).eval(), meta

"""The compute dtype under ``torch.autocast``, on every torch the project supports (>= 2.1).

``torch.is_autocast_enabled(device_type)`` and ``torch.get_autocast_dtype(device_type)`` exist from
torch 2.4; before, the same state is read per device kind: ``torch.is_autocast_enabled()`` (CUDA),
``torch.is_autocast_cpu_enabled()`` and ``torch.get_autocast_gpu_dtype()`` / ``get_autocast_cpu_dtype()``.
"""

from __future__ import annotations

import torch


def autocast_dtype(device_type: str) -> torch.dtype | None:
    """The dtype autocast runs ``device_type`` ops in, or None where autocast is off for it."""
    if hasattr(torch, "get_autocast_dtype"):  # torch >= 2.4: one API for every device kind
        if not torch.is_autocast_enabled(device_type):
            return None
        return torch.get_autocast_dtype(device_type)
    if device_type == "cpu":
        return torch.get_autocast_cpu_dtype() if torch.is_autocast_cpu_enabled() else None
    if device_type == "cuda":
        return torch.get_autocast_gpu_dtype() if torch.is_autocast_enabled() else None
    return None  # older torch has no autocast state for other device kinds that ops here would read

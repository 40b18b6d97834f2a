"""Float32 matmul precision on CUDA, set explicitly.

torch's defaults differ by library: TF32 off for matmuls (cuBLAS, which the sparse engine's GEMMs use)
and on for cuDNN convolutions (what a dense conv3d uses). Left alone, a dense/sparse comparison gives
tensor cores to one side only, and training runs its GEMMs in full fp32. Every CUDA run here sets both
flags together: ``fp32`` (both off, the trained numbers to ~1e-6) or ``tf32`` (both on: 10-bit mantissa
inputs, float32 accumulation; what training uses by default on CUDA).
"""

from __future__ import annotations

from contextlib import contextmanager

import torch

MODES = ("fp32", "tf32")


def set_fp32_precision(mode: str) -> None:
    """Set cuBLAS and cuDNN float32 matmuls/convolutions to ``fp32`` or ``tf32`` together."""
    if mode not in MODES:
        raise ValueError(f"float32 precision {mode!r}: expected one of {', '.join(MODES)}")
    on = mode == "tf32"
    torch.backends.cuda.matmul.allow_tf32 = on
    torch.backends.cudnn.allow_tf32 = on


def fp32_precision() -> str:
    """``fp32``, ``tf32`` or ``mixed`` (torch's defaults: cuBLAS off, cuDNN on)."""
    a, b = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    return "tf32" if a and b else "fp32" if not (a or b) else "mixed"


@contextmanager
def fp32_precision_as(mode: str):
    """``set_fp32_precision(mode)`` for the block, the previous flags restored after it."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    set_fp32_precision(mode)
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved

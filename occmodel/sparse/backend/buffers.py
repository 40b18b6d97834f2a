"""Reused per-thread work buffers for gathers, and the zero-row padding that missing neighbours read."""

from __future__ import annotations

import threading

import torch

_ZERO_ROWS: dict = {}
_WORK = threading.local()
# Gathered columns go into a reused per-thread buffer up to this many elements (32 MB of fp32 per
# buffer at most, three buffers per thread and autograd mode; the chunks of large maps need 2 MB, the
# zero-row pad of a 200k x 32 input 26 MB): a fresh allocation per gather costs page faults and cache
# misses that were up to 3x the gather itself on this CPU (BENCHMARKS.md, "Sparse engine").
WORK_MAX_ELEMS = 1 << 23
WORK_MIN_ELEMS = 1 << 16  # below: small allocations are cheap, and the buffer's views cost dispatches


def gather(x: torch.Tensor, idx: torch.Tensor, rows: int, reuse: bool, slot: int = 0) -> torch.Tensor:
    """``x.index_select(0, idx).view(rows, -1)``; with ``reuse`` (the chunks of split plans) written into
    this thread's reused buffer ``slot`` (valid until the next gather into the same slot)."""
    n = idx.shape[0] * x.shape[1]
    if not reuse or not WORK_MIN_ELEMS <= n <= WORK_MAX_ELEMS:
        return x.index_select(0, idx).view(rows, -1)
    return torch.index_select(x, 0, idx, out=buffer(slot, n, x).view(idx.shape[0], x.shape[1])).view(rows, -1)


def buffer(slot, n: int, like: torch.Tensor) -> torch.Tensor:
    """The first ``n`` elements of this thread's reused buffer ``slot`` for ``like``'s dtype and device
    (tensors made in inference mode cannot be written outside it, so each mode has its own)."""
    key = (slot, like.dtype, like.device, torch.is_inference_mode_enabled())
    bufs = getattr(_WORK, "bufs", None)
    if bufs is None:
        bufs = _WORK.bufs = {}
    buf = bufs.get(key)
    if buf is None or buf.numel() < n:
        buf = bufs[key] = torch.empty(max(n, 1 << 19), dtype=like.dtype, device=like.device)
    return buf[:n]


def padded(x: torch.Tensor, reuse: bool = False) -> torch.Tensor:
    """``x`` after one zero row (row 0: what missing neighbours read; row i + 1 is x's row i); a copy,
    no fill of the whole.
    ``reuse`` (split plans): the copy goes into this thread's reused buffer (a fresh one of this size
    costs page faults: ~1.5 ms of a 17 ms subm forward at 50k voxels), valid until the next such copy."""
    n = (x.shape[0] + 1) * x.shape[1]
    if reuse and WORK_MIN_ELEMS <= n <= WORK_MAX_ELEMS:
        out = buffer("pad", n, x).view(x.shape[0] + 1, x.shape[1])
        out[0].zero_()
        out[1:].copy_(x)
        return out
    key = (x.shape[1], x.dtype, str(x.device))
    z = _ZERO_ROWS.get(key)
    if z is None:
        z = _ZERO_ROWS[key] = torch.zeros((1, x.shape[1]), dtype=x.dtype, device=x.device)
    return torch.cat([z, x])

"""``occmodel eval`` and ``occmodel predict`` under ``torchrun``: each process takes a contiguous share
of the keyframes, and what a split's score is made of (integer counts, per-frame figures) is gathered
from every process and added up in rank order, so the figures equal one process's to the last digit.

The process group is training's (``occmodel.model.train.init_distributed``: gloo on CPUs, NCCL beside
it on GPUs). What travels between processes is JSON (numbers, lists, strings) in CPU byte tensors:
data, never objects to unpickle. Outside ``torchrun`` (WORLD_SIZE unset or 1) nothing here starts.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Sequence


def world_size() -> int:
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        return 1


@dataclass(frozen=True)
class OneProcess:
    """What a run outside ``torchrun`` is: rank 0 of 1 (the fields of training's ``Dist`` read here)."""

    rank: int = 0
    world: int = 1
    main: bool = True


def start(device: str):
    """Under ``torchrun``: the process group joined (training's ``Dist``: rank, world, this rank's
    device) and the device this process works on; else ``OneProcess()`` and ``device`` as given
    (nothing started, nothing imported)."""
    if world_size() <= 1:
        return OneProcess(), device
    from occmodel.model.train import init_distributed

    return init_distributed(device)


def stop(d) -> None:
    import torch.distributed as dist

    if d.world > 1 and dist.is_initialized():
        dist.destroy_process_group()


def share(items: Sequence, rank: int, world: int) -> list:
    """Rank ``rank``'s contiguous share of ``items``: shares differ in length by at most one, and
    together, in rank order, are ``items``."""
    n = len(items)
    return list(items[rank * n // world:(rank + 1) * n // world])


def gather_json(value, d) -> list:
    """Every rank's ``value`` (anything ``json.dumps`` takes), in rank order, on every rank."""
    if d.world <= 1:
        return [value]
    import torch
    import torch.distributed as dist

    body = torch.frombuffer(bytearray(json.dumps(value).encode()), dtype=torch.uint8)
    size = torch.tensor([body.numel()], dtype=torch.int64)
    sizes = [torch.zeros(1, dtype=torch.int64) for _ in range(d.world)]
    dist.all_gather(sizes, size)
    longest = int(max(s.item() for s in sizes))
    padded = torch.zeros(longest, dtype=torch.uint8)
    padded[:body.numel()] = body
    parts = [torch.zeros(longest, dtype=torch.uint8) for _ in range(d.world)]
    dist.all_gather(parts, padded)
    return [json.loads(bytes(p[: int(s.item())].numpy()).decode()) for p, s in zip(parts, sizes)]

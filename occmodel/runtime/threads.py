"""torch's CPU thread count: an explicit choice (``--threads N``) wins over a component's default.

torch has one intra-op thread count per process. The viewer runs the model on one thread by default
(``occviz.pipeline.sources.set_cpu_threads``); without this module that default silently replaced the
count a user asked for with ``occviz bench scene --threads N``.
"""

from __future__ import annotations

import torch

_explicit: int | None = None


def set_threads(n: int) -> None:
    """The user's choice: applied now, and kept over later defaults."""
    global _explicit
    if n < 1:
        raise ValueError(f"--threads {n}: expected a whole number >= 1")
    _explicit = n
    torch.set_num_threads(n)


def default_threads(n: int) -> int:
    """Apply ``n`` unless the user chose a count; returns the count in force."""
    if _explicit is None:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def explicit() -> int | None:
    return _explicit

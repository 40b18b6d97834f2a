"""Which torch device to run on: a name the user typed -> a ``torch.device`` this machine has.

torch itself accepts ``cuda`` on a machine without CUDA and fails later, deep inside the first
tensor copy, with a traceback; an unknown name fails with a parser message. Both are bad input:
``check_device`` refuses them in one line that lists what this machine has.
"""

from __future__ import annotations

import torch

from occmodel.runtime.errors import DataError


class DeviceError(DataError):
    """A device name this machine cannot run."""


def available_devices() -> list[str]:
    """The devices this machine can run, in the form ``--device`` takes them."""
    names = ["cpu"]
    if torch.cuda.is_available():
        n = torch.cuda.device_count()
        names += ["cuda"] + [f"cuda:{i}" for i in range(n)]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        names.append("mps")
    return names


def _have() -> str:
    names = available_devices()
    detail = ""
    if torch.cuda.is_available():
        detail = " (" + ", ".join(f"cuda:{i} {torch.cuda.get_device_name(i)}" for i in range(torch.cuda.device_count())) + ")"
    elif torch.version.cuda is None:
        detail = " (this torch build has no CUDA support)"
    return ", ".join(names) + detail


def check_device(name: str | torch.device, option: str = "--device") -> torch.device:
    """``name`` as a torch.device, or DeviceError naming what this machine has."""
    if isinstance(name, torch.device):
        dev = name
    else:
        try:
            dev = torch.device(str(name).strip())
        except (RuntimeError, ValueError):
            raise DeviceError(f"{option} {name}: unknown device; this machine has {_have()}") from None
    if dev.type == "cpu":
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"{option} {name}: CUDA is not available here; this machine has {_have()}")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DeviceError(f"{option} {name}: no such GPU; this machine has {_have()}")
        return dev
    if dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise DeviceError(f"{option} {name}: MPS is not available here; this machine has {_have()}")
        return dev
    raise DeviceError(f"{option} {name}: occmodel runs on cpu, cuda or mps; this machine has {_have()}")

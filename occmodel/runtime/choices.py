"""The fixed choices both command lines offer, declared once.

Typer checks them at the command line (a wrong value: its one-line usage error, exit 2) and lists them
in ``--help``; sessions check their TOML values against the same members. The layers below take a
member or its value: ``Precision(value)`` is the one check, and a member compares, hashes and prints as
its value, so dictionaries keyed by the plain strings serve both.

Free of imports beyond the standard library, so that help and sessions never load numpy or torch.
"""

from __future__ import annotations

from enum import Enum


class Choice(str, Enum):
    """A choice that prints as its value (``f"{Precision.bf16}"`` is ``bf16``, also in JSON)."""

    def __str__(self) -> str:
        return self.value

    @classmethod
    def values(cls) -> tuple[str, ...]:
        return tuple(m.value for m in cls)


def _choice(name: str, *values: str) -> type[Choice]:
    """A Choice whose members are named by their values (``-`` read as ``_``: ``Labels.openocc_v2``)."""
    return Choice(name, {v.replace("-", "_"): v for v in values}, module=__name__, qualname=name)


Precision = _choice("Precision", "fp32", "bf16")  # the model's arithmetic: the trained numbers, or bfloat16
Region = _choice("Region", "all", "front")  # which voxels a score counts (occmodel.eval.regions)
Labels = _choice("Labels", "occ3d", "openocc-v2")  # label sets (occmodel.data.labelsets)
Split = _choice("Split", "train", "val")
Layout = _choice("Layout", "occ3d", "per-scene")  # a prediction folder's layout (occmodel.predictions.folders)
Backend = _choice("Backend", "rerun", "viser")  # the viewer that shows a scene

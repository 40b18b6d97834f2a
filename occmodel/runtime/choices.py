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


class Precision(Choice):
    """The model's arithmetic: fp32 (the trained numbers) or bf16 (weights and features in bfloat16)."""

    fp32 = "fp32"
    bf16 = "bf16"


class Region(Choice):
    """Which voxels a score counts (``occmodel.eval.regions``)."""

    all = "all"
    front = "front"


class Labels(Choice):
    """Label sets (``occmodel.data.labelsets``): Occ3D-nuScenes or OpenOcc v2."""

    occ3d = "occ3d"
    openocc_v2 = "openocc-v2"


class Split(Choice):
    train = "train"
    val = "val"


class Layout(Choice):
    """A prediction folder's layout (``occmodel.predictions.folders``)."""

    occ3d = "occ3d"  # <dir>/<sample_token>.npz
    per_scene = "per-scene"  # <dir>/<scene>/<sample_token>/labels.npz


class Backend(Choice):
    """The viewer that shows a scene."""

    rerun = "rerun"
    viser = "viser"

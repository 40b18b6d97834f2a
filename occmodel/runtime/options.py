"""Command-line options both command lines take, defined once: the dataset (``--dataroot``, ``--version``,
``--occ-root``; opened by ``occmodel.data.dataroot.open_dataset``) and the fixed choices
(``occmodel.runtime.choices``), which typer checks before a command runs."""

from __future__ import annotations

import typer

from occmodel.runtime.choices import Precision, Region, Split

DATAROOT_HELP = "nuScenes root (default: the embedded synthetic dataset)"
REGION_HELP = ("voxels scored: all (Occ3D's protocol: mask_camera over the whole grid; the default) | "
               "front (mask_camera within CAM_FRONT: the paper's front-camera setting)")
PRECISION_HELP = ("the model's arithmetic: fp32 (the trained numbers) | bf16 (weights and features in bfloat16, GEMMs "
                  "accumulating in float32: several times faster GEMMs on CPUs with AMX and on GPUs; BENCHMARKS.md gives "
                  "what it changes)")
LABELS_HELP = ("label set of the ground truth and predictions: occ3d (gts/) | openocc-v2 (openocc_v2/); default: the one "
               "the dataroot holds")


def dataroot(help: str = DATAROOT_HELP):
    return typer.Option(None, "--dataroot", "--data", help=help)


DataRoot = dataroot()
Version = typer.Option(None, "--version", help="nuScenes version folder, e.g. v1.0-mini or v1.0-trainval (detected when only "
                       "one is present)")
OccRoot = typer.Option(None, "--occ-root", help="folder holding the ground truth (Occ3D's gts/, or openocc_v2/) when it is not "
                       "the dataroot")


def region(help: str = REGION_HELP):
    return typer.Option(Region.all, "--region", help=help)


def precision(help: str = PRECISION_HELP):
    return typer.Option(Precision.fp32, "--precision", help=help)


def labels(help: str = LABELS_HELP):
    return typer.Option(None, "--labels", help=help)


def split(default: Split | None = Split.val, help: str | None = "train or val"):
    return typer.Option(default, "--split", help=help)


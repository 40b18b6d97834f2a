"""Shared pieces of the viewer tests: a tiny random-init checkpoint and the CLI runner."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from occmodel import checkpoint as ckpt
from occmodel.network import ModelConfig, OccupancyNet

# Three levels -> decoder depth 2. Occupancy biases at 0 make each decoder level keep some generated
# voxels and prune others, so every levels/<k>/{generated,kept,pruned} set is non-empty.
TINY = dict(enc_channels=[8, 16, 16], sem_channels=[8, 16, 32])


def save_tiny_checkpoint(folder: Path) -> Path:
    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig(**TINY))
    with torch.no_grad():
        for head in net.completion.cls:
            head.bias.fill_(0.0)
    return ckpt.save(folder / "tiny.safetensors", net.eval(), np.ones(18))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("tiny-model"))


@pytest.fixture(scope="session")
def tiny_predictor(tiny_checkpoint):
    from occmodel.predictor import Predictor

    return Predictor(tiny_checkpoint)


def occviz(*args, cwd=None, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "occviz.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout)

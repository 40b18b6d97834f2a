"""`occmodel train --resume` after SIGKILL: a run killed anywhere (mid-epoch, mid-write of the state or of the
checkpoint, between the last epoch's two files) and resumed ends with the weights of an uninterrupted run of the
same steps, and running the finished command again does nothing and exits 0."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from conftest import run_cli
from faultutil import run_killed_at
from occmodel.runtime.atomic import PARTIAL

# the tiny network on 3 frames, one per step, 2 epochs; a resume state after every step
ARGS = ("--epochs", 2, "--batch-size", 1, "--lr", 1e-3, "--limit-frames", 3, "--seed", 3, "--save-every", 1,
        "--enc-channels", "8,16,16", "--sem-channels", "8,16,32", "--cameras", "CAM_FRONT", "--sweeps", 1, "--threads", 1)


def train_args(data: Path, out: Path, *extra) -> tuple:
    return ("train", "--data", data, "--out", out, *ARGS, *extra)


def state(out: Path) -> dict:
    return torch.load(out.with_name(out.stem + ".state.pt"), map_location="cpu", weights_only=True)


def max_difference(a: Path, b: Path) -> float:
    wa, wb = load_file(str(a)), load_file(str(b))
    assert set(wa) == set(wb)
    return max(float((wa[k].double() - wb[k].double()).abs().max()) if wa[k].numel() else 0.0 for k in wa)


@pytest.fixture(scope="module")
def uninterrupted(small_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("whole") / "m.safetensors"
    r = run_cli("occmodel", *train_args(small_dataset, out))
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def partials(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(PARTIAL))


@pytest.mark.parametrize("suffix, nth, where", [
    (".state.pt", 2, "mid-epoch"),  # epoch 1's second state lies written but unpublished: resume after step 1
    (".safetensors", 1, "between epochs"),  # epoch 1's state published, its weights not
    pytest.param(".json", 1, "between the weights and their config", marks=pytest.mark.slow),  # no config yet
    pytest.param(".json", 2, "at the end", marks=pytest.mark.slow),  # the last epoch's state and weights published, the config not
])
def test_a_killed_run_resumes_to_the_weights_of_an_uninterrupted_one(small_dataset, tmp_path, uninterrupted,
                                                                      suffix, nth, where):
    out = tmp_path / "m.safetensors"
    r = run_killed_at(suffix, nth, "occmodel", *train_args(small_dataset, out))
    assert r.returncode == -signal.SIGKILL, r.stdout + r.stderr
    assert partials(tmp_path), "killed before the write was published: its temporary file is left"
    st = state(out)
    steps = st["steps_per_epoch"]
    assert steps >= 2
    assert (st["epoch"], st["step"]) == {"mid-epoch": (0, 1), "between epochs": (1, 0),
                                         "between the weights and their config": (1, 0), "at the end": (2, 0)}[where]

    r = run_cli("occmodel", *train_args(small_dataset, out, "--resume"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert max_difference(out, uninterrupted) <= 1e-6
    assert partials(tmp_path) == [], "a resumed run tidies the temporaries a killed one left"
    assert (state(out)["epoch"], state(out)["step"]) == (2, 0)


def test_running_a_finished_command_again_does_nothing_and_exits_0(small_dataset, tmp_path, uninterrupted):
    folder = uninterrupted.parent
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    r = run_cli("occmodel", *train_args(small_dataset, uninterrupted, "--resume"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "already trained for 2 of 2 epochs: nothing to do" in r.stdout
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_a_killed_predict_resumes_to_the_files_of_an_uninterrupted_one(small_dataset, tiny_checkpoint, tmp_path):
    args = ("predict", "--data", small_dataset, "--checkpoint", tiny_checkpoint, "--split", "train", "--limit", 3)
    whole = tmp_path / "whole"
    assert run_cli("occmodel", *args, "--out", whole).returncode == 0
    out = tmp_path / "killed"
    r = run_killed_at(".npz", 2, "occmodel", *args, "--out", out)  # the second file written, not yet published
    assert r.returncode == -signal.SIGKILL, r.stdout + r.stderr
    assert len([p for p in out.iterdir() if p.suffix == ".npz"]) == 1
    r = run_cli("occmodel", *args, "--out", out)
    assert r.returncode == 0, r.stderr
    published = {p.name: p.read_bytes() for p in out.iterdir() if not p.name.endswith(PARTIAL)}
    assert published == {p.name: p.read_bytes() for p in whole.iterdir()}

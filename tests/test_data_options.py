"""occmodel reads datasets the way occviz does: ``--version`` and ``--occ-root`` (the ground truth outside the
nuScenes root) on every command that reads one, scored the same as the ordinary layout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from conftest import ENV, refused_choice, run_cli

REPO = Path(__file__).resolve().parents[1]
PREDS = "tests/data/small-preds"  # as tests/data/small-preds-eval.json was made: relative to the repository
TIMING = {"seconds", "median_latency_s"}


@pytest.fixture(scope="module")
def split_layout(small_dataset, tmp_path_factory) -> tuple[Path, Path]:
    """The small dataset with its Occ3D labels (gts/ and annotations.json) moved out of the nuScenes root."""
    base = tmp_path_factory.mktemp("split-layout")
    root, occ = base / "nuscenes", base / "occ3d"
    shutil.copytree(small_dataset, root)
    occ.mkdir()
    for name in ("gts", "annotations.json"):
        shutil.move(str(root / name), str(occ / name))
    return root, occ


def _eval(tmp_path: Path, name: str, *args) -> dict:
    js = tmp_path / f"{name}.json"
    r = run_cli("occmodel", "eval", "--split", "train", "--pred", PREDS, "--json", js, *args, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return json.loads(js.read_text())


def test_eval_with_the_labels_elsewhere_gives_the_figures_of_the_ordinary_layout(small_dataset, split_layout, tmp_path):
    root, occ = split_layout
    moved = _eval(tmp_path, "moved", "--data", root, "--occ-root", occ, "--version", "v1.0-mini")
    # the voxel figures an earlier build wrote for this dataset in its ordinary layout (tests/data/README.md)
    want = json.loads((REPO / "tests" / "data" / "small-preds-eval.json").read_text())
    for key, value in want.items():
        if key not in TIMING:
            assert moved[key] == value, key
    # RayIoU (cast from the moved labels, cached apart from the ordinary layout's) as the ordinary layout scores it
    assert moved["rayiou"] == _eval(tmp_path, "ordinary", "--data", small_dataset)["rayiou"]


def test_without_occ_root_the_empty_split_says_to_pass_it_in_one_line(split_layout):
    root, _ = split_layout
    r = run_cli("occmodel", "eval", "--data", root, "--split", "train", "--pred", PREDS, cwd=REPO)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "annotations.json: pass --occ-root" in r.stderr, r.stderr


def test_a_version_the_dataroot_lacks_is_one_line_on_both_command_lines(small_dataset, tmp_path):
    for r in (run_cli("occmodel", "eval", "--data", small_dataset, "--version", "v1.0-trainval", "--pred", PREDS, cwd=REPO),
              run_cli("occviz", "list", "--dataroot", small_dataset, "--version", "v1.0-trainval")):
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "v1.0-trainval" in r.stderr, r.stderr


@pytest.mark.parametrize("program,args,option,value,choices", [
    ("occmodel", ["eval"], "--labels", "openocc", ("occ3d", "openocc-v2")),
    ("occmodel", ["predict", "--out", "p"], "--format", "flat", ("occ3d", "per-scene")),
    ("occmodel", ["eval"], "--region", "back", ("all", "front")),
    ("occviz", ["worst", "--out", "w.rrd"], "--region", "back", ("all", "front")),
], ids=["eval-labels", "predict-format", "eval-region", "worst-region"])
def test_a_value_outside_an_option_s_choices_is_refused_before_any_work(program, args, option, value, choices, tmp_path):
    env = {**ENV, "OCCVIZ_DATA_DIR": str(tmp_path / "data")}  # an empty cache: nothing may be generated
    refused_choice(run_cli(program, *args, option, value, cwd=tmp_path, env=env), option, value, *choices)
    assert list(tmp_path.iterdir()) == []

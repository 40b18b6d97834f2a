"""`occmodel eval --pred A --pred B`: A and B equal two single evaluations and the printed and written B − A is
their difference; each class's IoU is printed beside what its voxels were taken for. Oracle: predictions
hand-made from the ground truth (GT itself; GT with one class relabelled as another), scored one at a time."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occmodel.classes import CLASS_NAMES, FREE
from occmodel.data.nuscenes import NuScenes
from occmodel.eval.metrics import evaluation_mask
from conftest import run_cli


@pytest.fixture(scope="module")
def folders(small_dataset, tmp_path_factory):
    """A = GT; B = GT with the val frames' most common class in the evaluation mask relabelled as another
    class present (``moved`` -> ``into``); returns (A, B, moved, into)."""
    ds = NuScenes(small_dataset)
    val = [(s, t) for s in ds.split_scenes("val") for t in ds.sample_tokens(s)]
    frames = [ds.frame(t) for _, t in val]
    counts = sum(np.bincount(f.gt.semantics[evaluation_mask(f)], minlength=18) for f in frames)
    counts[FREE] = 0
    moved, into = (int(c) for c in np.argsort(-counts)[:2])
    root = tmp_path_factory.mktemp("cmp")
    a, b = root / "a", root / "b"
    a.mkdir()
    b.mkdir()
    for f in frames:
        np.savez_compressed(a / f"{f.sample_token}.npz", semantics=f.gt.semantics)
        sem = f.gt.semantics.copy()
        sem[sem == moved] = into
        np.savez_compressed(b / f"{f.sample_token}.npz", semantics=sem)
    return a, b, CLASS_NAMES[moved], CLASS_NAMES[into]


@pytest.fixture(scope="module")
def singles(small_dataset, folders, tmp_path_factory):
    out = tmp_path_factory.mktemp("singles")
    got = []
    for k, folder in enumerate(folders[:2]):
        js = out / f"{k}.json"
        r = run_cli("occmodel", "eval", "--pred", folder, "--data", small_dataset, "--json", js)
        assert r.returncode == 0, r.stderr
        got.append((r.stdout, json.loads(js.read_text())))
    return got


def test_two_folders_are_two_single_evals_and_their_difference(small_dataset, folders, singles, tmp_path):
    js = tmp_path / "cmp.json"
    r = run_cli("occmodel", "eval", "--pred", folders[0], "--pred", folders[1], "--pred-name", "gt", "--pred-name", "moved",
                "--data", small_dataset, "--json", js)
    assert r.returncode == 0, r.stderr
    doc = json.loads(js.read_text())
    (_, a), (_, b) = singles
    assert doc["names"] == ["gt", "moved"]
    for side, want in (("a", a), ("b", b)):
        for key in ("confusion", "class_iou", "miou", "iou", "precision", "recall", "f1", "bands", "rayiou", "frames"):
            assert doc[side][key] == want[key], (side, key)
    d = doc["difference"]
    assert d["miou"] == pytest.approx(b["miou"] - a["miou"]) and d["miou"] < 0
    assert d["iou"] == pytest.approx(b["iou"] - a["iou"])
    assert d["class_iou"] == [None if x is None or y is None else pytest.approx(y - x) for x, y in zip(a["class_iou"], b["class_iou"])]
    assert d["rayiou"]["mean"] == pytest.approx(b["rayiou"]["mean"] - a["rayiou"]["mean"])
    for band in a["bands"]:
        assert d["bands"][band]["miou"] == pytest.approx(b["bands"][band]["miou"] - a["bands"][band]["miou"])
    # the printed table: A, B and B - A in percent and points
    moved = folders[2]
    row = next(ln for ln in r.stdout.splitlines() if ln.strip("│ ").startswith(moved + " "))
    ia, ib = a["class_iou"][CLASS_NAMES.index(moved)], b["class_iou"][CLASS_NAMES.index(moved)]
    assert f"{100 * ia:.1f}" in row and f"{100 * ib:.1f}" in row and f"{100 * (ib - ia):+.1f}" in row
    mrow = next(ln for ln in r.stdout.splitlines() if ln.strip("│ ").startswith("mIoU"))
    assert f"{100 * (b['miou'] - a['miou']):+.1f}" in mrow


def test_eval_prints_what_each_class_was_taken_for(folders, singles):
    (out_a, _), (out_b, _) = singles
    moved, into = folders[2], folders[3]
    row = next(ln for ln in out_b.splitlines() if ln.strip("│ ").startswith(moved + " "))
    assert f"{into} 100 %" in row  # every voxel of the relabelled class predicted as the other
    row_a = next(ln for ln in out_a.splitlines() if ln.strip("│ ").startswith(moved + " "))
    assert into not in row_a and "%" not in row_a  # GT itself: nothing was taken for anything else

"""Prediction folders: both layouts read and detected, `occmodel predict` writes what `occmodel eval --pred`
scores identically to the checkpoint it came from, and bad folders or files get one line naming them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occmodel.classes import FREE
from occmodel.data.nuscenes import NuScenes
from occmodel.data.keyframes import split_tokens
from occmodel.pipeline.evaluate import evaluate
from conftest import refused_choice, run_cli


def gt_of(ds, tok):
    scene, _ = ds.resolve(tok)
    return ds.occ.load(scene.name, tok)


def write_occ3d(folder, arrays: dict, key="semantics"):
    folder.mkdir(parents=True, exist_ok=True)
    for tok, arr in arrays.items():
        if key is None:
            np.savez(folder / f"{tok}.npz", arr)  # positional: stored as arr_0
        else:
            np.savez_compressed(folder / f"{tok}.npz", **{key: arr})


@pytest.fixture(scope="module")
def ds(small_dataset):
    return NuScenes(small_dataset)


@pytest.fixture(scope="module")
def val_tokens(ds):
    return split_tokens(ds, "val")


@pytest.mark.parametrize("key", ["semantics", "arr_0", "labels", None])
def test_ground_truth_as_predictions_scores_perfectly_in_the_occ3d_layout(ds, val_tokens, tmp_path, key):
    # The oracle is the definition of the metrics: predicting the ground truth gives IoU = mIoU = 1.
    write_occ3d(tmp_path / "p", {t: gt_of(ds, t).semantics for t in val_tokens}, key)
    res = evaluate(ds, pred=tmp_path / "p", progress=False)
    assert res["layout"] == "occ3d" and res["frames"] == len(val_tokens) and res["missing"] == 0
    assert res["miou"] == 1.0 and res["iou"] == 1.0 and res["precision"] == 1.0 and res["recall"] == 1.0


def test_sparseocc_files_are_read_by_their_pred_key(ds, val_tokens, tmp_path):
    # SparseOcc saves `pred` beside other arrays: the prediction is `pred`, not whichever array comes first
    (tmp_path / "p").mkdir()
    free = np.full((200, 200, 16), FREE, np.uint8)
    for t in val_tokens:
        np.savez(tmp_path / "p" / f"{t}.npz", a_first=free, pred=gt_of(ds, t).semantics)
    res = evaluate(ds, pred=tmp_path / "p", progress=False)
    assert res["miou"] == 1.0 and res["iou"] == 1.0


def test_per_scene_layout_is_detected_and_all_free_scores_zero(ds, val_tokens, tmp_path):
    root = tmp_path / "flashocc"
    for t in val_tokens:
        scene, _ = ds.resolve(t)
        (root / scene.name / t).mkdir(parents=True)
        np.savez(root / scene.name / t / "labels.npz", semantics=np.full((200, 200, 16), FREE, np.uint8),
                 mask_camera=np.ones((200, 200, 16), np.uint8))
    res = evaluate(ds, pred=root, progress=False)
    assert res["layout"] == "per-scene" and res["frames"] == len(val_tokens)
    assert res["iou"] == 0.0 and np.isnan(res["precision"])  # nothing predicted occupied


def test_predict_then_eval_pred_equals_eval_checkpoint_to_the_last_digit(small_dataset, tiny_checkpoint, tmp_path):
    ref = tmp_path / "ckpt.json"
    # the same region on both sides, named: the comparison must not hang on two defaults agreeing
    r = run_cli("occmodel", "eval", "--checkpoint", tiny_checkpoint, "--data", small_dataset, "--region", "all", "--json", ref)
    assert r.returncode == 0, r.stderr
    want = json.loads(ref.read_text())
    for fmt in ("occ3d", "per-scene"):
        out = tmp_path / fmt
        r = run_cli("occmodel", "predict", "--checkpoint", tiny_checkpoint, "--data", small_dataset, "--split", "val", "--out", out, "--format", fmt)
        assert r.returncode == 0, r.stderr
        got_path = tmp_path / f"{fmt}.json"
        r = run_cli("occmodel", "eval", "--pred", out, "--data", small_dataset, "--region", "all", "--json", got_path)
        assert r.returncode == 0, r.stderr
        assert f"{fmt} layout" in r.stdout
        got = json.loads(got_path.read_text())
        assert got["region"] == want["region"] == "all"
        for k in ("confusion", "class_iou", "miou", "iou", "precision", "recall", "f1", "frames", "bands"):
            assert got[k] == want[k], (fmt, k)


def test_predict_resumes_and_leaves_no_partial_files(small_dataset, tiny_checkpoint, tmp_path, ds, val_tokens):
    out = tmp_path / "p"
    args = ["predict", "--checkpoint", tiny_checkpoint, "--data", small_dataset, "--out", out]
    assert run_cli("occmodel", *args).returncode == 0
    first = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(first) == sorted(f"{t}.npz" for t in val_tokens)
    (out / f"{val_tokens[0]}.npz").unlink()
    r = run_cli("occmodel", *args)
    assert r.returncode == 0 and "wrote 1 prediction to" in r.stdout and f"{len(val_tokens) - 1} already there" in r.stdout
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first  # same bytes: resumed, not redone differently
    assert not list(out.glob(".*"))
    r = run_cli("occmodel", *args[:-2], "--out", out, "--format", "per-scene")
    assert r.returncode == 2 and "already holds the occ3d layout" in r.stderr


def _eval_pred(folder, small_dataset, *extra):
    return run_cli("occmodel", "eval", "--pred", folder, "--data", small_dataset, *extra)


@pytest.mark.parametrize("bad, what", [
    (np.zeros((200, 200, 8), np.uint8), "shape (200, 200, 8)"),
    (np.zeros((200, 200, 16), np.float32), "dtype float32"),
    (np.full((200, 200, 16), 18, np.uint8), "class ids 18..18"),
])
def test_a_bad_prediction_file_gets_one_line_naming_it(ds, val_tokens, small_dataset, tmp_path, bad, what):
    arrays = {t: gt_of(ds, t).semantics for t in val_tokens}
    arrays[val_tokens[1]] = bad
    write_occ3d(tmp_path / "p", arrays)
    json_out = tmp_path / "r.json"
    r = _eval_pred(tmp_path / "p", small_dataset, "--json", json_out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{val_tokens[1]}.npz" in lines[0] and what in lines[0], r.stderr
    assert not json_out.exists()


def test_a_folder_in_neither_layout_names_both(small_dataset, tmp_path):
    (tmp_path / "junk" / "a").mkdir(parents=True)
    (tmp_path / "junk" / "a" / "x.txt").write_text("x")
    r = _eval_pred(tmp_path / "junk", small_dataset)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "<dir>/<sample_token>.npz" in r.stderr and "<dir>/<scene_name>/<sample_token>/labels.npz" in r.stderr


def test_missing_predictions_are_counted_and_refused_unless_allowed(ds, val_tokens, small_dataset, tmp_path):
    write_occ3d(tmp_path / "p", {t: gt_of(ds, t).semantics for t in val_tokens[1:]})
    r = _eval_pred(tmp_path / "p", small_dataset)
    assert r.returncode == 2 and f"1 of {len(val_tokens)} val keyframes have no prediction" in r.stderr
    assert "--allow-missing" in r.stderr
    r = _eval_pred(tmp_path / "p", small_dataset, "--allow-missing")
    assert r.returncode == 0, r.stderr
    assert f"{len(val_tokens) - 1} frames scored" in r.stdout and "1 without a prediction" in r.stdout


def test_tokens_the_dataset_does_not_know_are_reported(ds, val_tokens, small_dataset, tmp_path):
    arrays = {t: gt_of(ds, t).semantics for t in val_tokens}
    arrays["0" * 32] = arrays[val_tokens[0]]
    write_occ3d(tmp_path / "p", arrays)
    r = _eval_pred(tmp_path / "p", small_dataset)
    assert r.returncode == 0, r.stderr
    assert "1 predictions for sample tokens the dataset does not know" in r.stdout and "0" * 32 in r.stdout


def test_the_scoring_bench_builds_a_dataset_of_the_size_asked_and_scores_it(small_dataset, tmp_path):
    from occmodel.bench.scoring import format_report, run_scoring_bench

    res = run_scoring_bench(small_dataset, frames=45, tmp_root=tmp_path)
    assert res["frames"] == 45  # 45 keyframes in 2 scenes, every one with GT and a prediction
    assert 0.0 < res["miou"] < 1.0  # 10 % relabelled: imperfect, far from nothing
    assert "scoring 45 keyframes" in format_report(res)
    assert not list(tmp_path.iterdir())  # the bench dataset is removed


def test_predict_refuses_an_out_that_is_a_file_or_holds_something_else(small_dataset, tmp_path):
    (tmp_path / "file").write_text("x")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("x")
    for out, fmt, what in ((tmp_path / "file", "occ3d", "is a file"), (tmp_path / "junk", "occ3d", "holds no predictions")):
        r = run_cli("occmodel", "predict", "--data", small_dataset, "--out", out, "--format", fmt)
        assert r.returncode == 2 and what in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    refused_choice(run_cli("occmodel", "predict", "--data", small_dataset, "--out", tmp_path / "new", "--format", "bev"),
                   "--format", "bev", "occ3d", "per-scene")
    assert not (tmp_path / "new").exists() and sorted(p.name for p in (tmp_path / "junk").iterdir()) == ["notes.txt"]

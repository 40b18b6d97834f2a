"""`occmodel eval` with RayIoU: the JSON's shape, the ground truth scoring 1.0, agreement with rays cast and
counted here, and --no-rayiou."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from occmodel.classes import CLASS_NAMES, FREE


@pytest.fixture(scope="module")
def gt_folder(small_dataset, tmp_path_factory):
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(small_dataset)
    out = tmp_path_factory.mktemp("gtpred")
    for scene in ds.split_scenes("train"):
        for tok in ds.sample_tokens(scene):
            with np.load(small_dataset / "gts" / ds.scene(scene).name / tok / "labels.npz") as z:
                np.savez_compressed(out / f"{tok}.npz", semantics=z["semantics"])
    return out


def eval_json(small_dataset, tmp_path, *args):
    from occmodel.cli import app

    js = tmp_path / "e.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(small_dataset), "--split", "train", "--json", str(js), *map(str, args)])
    assert r.exit_code == 0, r.output
    return r.output, json.loads(js.read_text())


def test_ground_truth_as_prediction_has_rayiou_one_in_the_documented_shape(small_dataset, gt_folder, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    text, res = eval_json(small_dataset, tmp_path, "--pred", gt_folder)
    ray = res["rayiou"]
    assert set(ray) == {"mean", "at", "class", "frames", "rays"} and set(ray["at"]) == {"1", "2", "4"}
    assert ray["mean"] == 1.0 and all(v == 1.0 for v in ray["at"].values())
    assert set(ray["class"]) == set(CLASS_NAMES[:17]) and ray["frames"] == 3 and ray["rays"] > 0
    assert "RayIoU" in text and "100.0" in text
    assert list((tmp_path / "cache" / "occviz" / "rays").glob("*.rays"))  # the ground truth's rays were cached


def test_rayiou_equals_rays_cast_and_counted_here(small_dataset, tmp_path, monkeypatch):
    """A prediction shifted by one voxel in x: the figures equal counts made here from full casts of both
    volumes (every ray, not only those scoring keeps) with the protocol's rules written out."""
    from occmodel.data.nuscenes import NuScenes
    from occmodel.eval import rayiou

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    ds = NuScenes(small_dataset)
    tokens = [t for s in ds.split_scenes("train") for t in ds.sample_tokens(s)]
    folder = tmp_path / "shifted"
    folder.mkdir()
    gt_c, pred_c, tp_c = np.zeros(17), np.zeros(17), np.zeros((3, 17))
    for tok in tokens:
        scene, _ = ds.resolve(tok)
        with np.load(small_dataset / "gts" / scene.name / tok / "labels.npz") as z:
            gt = z["semantics"]
        pred = np.full_like(gt, FREE)
        pred[1:] = gt[:-1]
        np.savez_compressed(folder / f"{tok}.npz", semantics=pred)
        origins = rayiou.dataset_origins(ds, tok)
        dirs = rayiou.ray_directions()
        gl, gd = (np.asarray(a) for a in rayiou.cast(gt, origins, dirs))
        pl, pd = (np.asarray(a) for a in rayiou.cast(pred, origins, dirs))
        keep = gl != FREE
        for c in range(17):
            gt_c[c] += (keep & (gl == c)).sum()
            pred_c[c] += (keep & (pl == c)).sum()
            for j, t in enumerate((1.0, 2.0, 4.0)):
                tp_c[j, c] += (keep & (gl == c) & (pl == c) & (np.abs(pd - gd) < t)).sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = tp_c / (gt_c + pred_c - tp_c)
    at = [np.nanmean(iou[j]) for j in range(3)]
    _, res = eval_json(small_dataset, tmp_path, "--pred", folder)
    ray = res["rayiou"]
    assert [ray["at"][k] for k in ("1", "2", "4")] == pytest.approx(at, abs=1e-12)
    assert ray["mean"] == pytest.approx(np.mean(at), abs=1e-12)
    assert ray["at"]["1"] < ray["at"]["4"]  # a one-voxel shift costs more at the tight threshold


def test_no_rayiou_leaves_it_out(small_dataset, gt_folder, tmp_path):
    text, res = eval_json(small_dataset, tmp_path, "--pred", gt_folder, "--no-rayiou")
    assert "rayiou" not in res and "RayIoU" not in text

"""What the commands print reads whole wherever it goes: tables piped to a file or another program keep every
token and figure whole, listings come as JSON too, and splits are shown. Oracles: the dataset's own tables
(scene.json, annotations.json) read here with json, and predictions hand-made from the ground truth."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from occmodel.classes import FREE
from occmodel.data.nuscenes import NuScenes
from conftest import ENV, refused_choice, run_cli

PIPED = {k: v for k, v in ENV.items() if k != "COLUMNS"}  # stdout is a pipe and no width is given: rich's 80


@pytest.fixture(scope="module")
def ds(small_dataset):
    return NuScenes(small_dataset)


@pytest.fixture(scope="module")
def tables(small_dataset):
    scenes = json.loads((small_dataset / "v1.0-mini" / "scene.json").read_text())
    ann = json.loads((small_dataset / "annotations.json").read_text())
    split = {n: "train" for n in ann["train_split"]} | {n: "val" for n in ann["val_split"]}
    return scenes, split


def test_piped_list_holds_whole_tokens_and_each_scenes_split(small_dataset, tables):
    scenes, split = tables
    r = run_cli("occviz", "list", "--dataroot", small_dataset, env=PIPED)
    assert r.returncode == 0, r.stderr
    assert "…" not in r.stdout
    for s in scenes:
        line = next(ln for ln in r.stdout.splitlines() if s["token"] in ln)  # the whole token, on one line
        assert s["name"] in line and f" {split[s['name']]} " in line


def test_list_split_shows_only_that_splits_scenes_and_json_holds_the_rows(small_dataset, tables):
    scenes, split = tables
    for want in ("train", "val"):
        r = run_cli("occviz", "list", "--dataroot", small_dataset, "--split", want, "--json", "-", env=PIPED)
        assert r.returncode == 0, r.stderr
        rows = json.loads(r.stdout)["rows"]  # stdout is the JSON alone
        expected = [s for s in scenes if split[s["name"]] == want]
        assert [(x["token"], x["name"], x["split"], x["keyframes"]) for x in rows] == \
               [(s["token"], s["name"], want, s["nbr_samples"]) for s in expected]
    refused_choice(run_cli("occviz", "list", "--dataroot", small_dataset, "--split", "test"), "--split", "test", "train", "val")


def test_piped_worst_holds_whole_tokens_and_headers_and_json_ranks_the_frames(small_dataset, ds, tmp_path):
    # GT everywhere but one frame predicted all free: that frame ranks first with mIoU 0, the others score 1
    val = [t for s in ds.split_scenes("val") for t in ds.sample_tokens(s)]
    bad = val[1]
    folder = tmp_path / "p"
    folder.mkdir()
    for t in val:
        gt = ds.occ.load(ds.resolve(t)[0].name, t).semantics
        np.savez(folder / f"{t}.npz", semantics=np.full_like(gt, FREE) if t == bad else gt)
    js = tmp_path / "worst.json"
    r = run_cli("occviz", "worst", "--dataroot", small_dataset, "--pred", folder, "--top", len(val), "--by", "rayiou",
                "--out", tmp_path / "w.rrd", "--json", js, env=PIPED)
    assert r.returncode == 0, r.stderr
    assert "…" not in r.stdout
    for t in val:
        assert t in r.stdout
    assert "RayIoU %" in r.stdout and "mIoU %" in r.stdout
    doc = json.loads(js.read_text())
    assert doc["by"] == "rayiou" and doc["frames_scored"] == len(val)
    assert [x["rank"] for x in doc["rows"]] == list(range(1, len(val) + 1))
    assert doc["rows"][0]["sample_token"] == bad and doc["rows"][0]["miou"] == 0.0 and doc["rows"][0]["score"] == 0.0
    assert all(x["miou"] == 1.0 and x["iou"] == 1.0 for x in doc["rows"][1:])
    assert sorted(x["sample_token"] for x in doc["rows"]) == sorted(val)


@pytest.fixture(scope="module")
def two_folders(ds, tmp_path_factory):
    """A = GT of the val scene, B = GT with its most common class set free."""
    scene = ds.split_scenes("val")[0]
    root = tmp_path_factory.mktemp("two")
    a, b = root / "a", root / "b"
    a.mkdir()
    b.mkdir()
    for t in ds.sample_tokens(scene):
        gt = ds.occ.load(scene, t).semantics
        np.savez_compressed(a / f"{t}.npz", semantics=gt)
        common = np.bincount(gt[gt != FREE]).argmax()
        np.savez_compressed(b / f"{t}.npz", semantics=np.where(gt == common, FREE, gt).astype(np.uint8))
    return scene, a, b


def test_scene_and_render_with_two_folders_print_the_summary_a_recording_holds(small_dataset, ds, two_folders, tmp_path):
    from rrdutil import Recording

    scene, a, b = two_folders
    token = ds.sample_tokens(scene)[1]
    rrd = tmp_path / "cmp.rrd"
    pred = ["--pred", a, "--pred", b, "--pred-name", "gt", "--pred-name", "erased"]
    r = run_cli("occviz", "scene", token, "--dataroot", small_dataset, *pred, "--frames", 1, "--save", rrd, env=PIPED)
    assert r.returncode == 0, r.stderr
    text = Recording(rrd).rows("summary", "TextDocument:text")[0][1]
    summary = text[0] if isinstance(text, list) else text
    assert "B − A" in summary and summary.strip() in r.stdout
    assert re.search(r"wrote 1 keyframe of \S+ to .* in \d+\.\d s, [\d.]+ frames/s", r.stdout), r.stdout
    r = run_cli("occviz", "render", token, "--dataroot", small_dataset, *pred, "--out", tmp_path / "f.png", env=PIPED)
    assert r.returncode == 0, r.stderr
    assert summary.strip() in r.stdout  # the same frame, the same summary


def test_piped_eval_of_a_model_keeps_every_table_whole(small_dataset, tiny_checkpoint):
    # the why-missed tables are Markdown: piped, they come as their source, not rendered into 80 columns and cut
    r = run_cli("occmodel", "eval", "--checkpoint", tiny_checkpoint, "--data", small_dataset, "--split", "train",
                "--limit", 1, "--no-rayiou", env=PIPED)
    assert r.returncode == 0, r.stderr
    assert "…" not in r.stdout
    assert "| stage |" in r.stdout and "predicted instead" in r.stdout
    assert "1 frame scored" in r.stdout

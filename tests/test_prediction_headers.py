"""A damaged or wrong prediction file stops a run before the first frame is scored (the file's npz header
is read up front), and the messages around prediction folders say what is wrong. Oracle: files broken here
by hand (truncated, another key, shape or dtype), placed last so that only an up-front check finds them first."""

from __future__ import annotations

import numpy as np
import pytest

from occmodel.data.nuscenes import NuScenes
from occmodel.data.keyframes import split_tokens
from occmodel.pipeline.frames import Item, frame_results
from occmodel.predictions.folders import DirectorySource
from occmodel.runtime.errors import DataError
from conftest import run_cli


@pytest.fixture(scope="module")
def ds(small_dataset):
    return NuScenes(small_dataset)


def gt(ds, token):
    return ds.occ.load(ds.resolve(token)[0].name, token).semantics


def folder_with_last_broken(ds, root, how: str):
    tokens = split_tokens(ds, "val")
    root.mkdir()
    for t in tokens:
        np.savez_compressed(root / f"{t}.npz", semantics=gt(ds, t))
    last = root / f"{tokens[-1]}.npz"
    if how == "truncated":
        data = last.read_bytes()
        last.write_bytes(data[: len(data) // 2])
    elif how == "key":
        np.savez_compressed(last, a=gt(ds, tokens[-1]), b=gt(ds, tokens[-1]))
    elif how == "shape":
        np.savez_compressed(last, semantics=gt(ds, tokens[-1])[:, :, :8])
    elif how == "dtype":
        np.savez_compressed(last, semantics=gt(ds, tokens[-1]).astype(np.float32))
    return tokens


BROKEN = [("truncated", "not a readable .npz"), ("key", "no 'semantics'"), ("shape", "shape (200, 200, 8)"),
          ("dtype", "dtype float32")]


@pytest.mark.parametrize("how, what", BROKEN)
def test_a_broken_last_file_stops_the_run_before_the_first_frame(ds, tmp_path, how, what):
    tokens = folder_with_last_broken(ds, tmp_path / "p", how)
    items = [Item(t, ds.sample_tokens(ds.resolve(t)[0].token).index(t)) for t in tokens]
    run = frame_results(ds, items, [DirectorySource(tmp_path / "p")])
    with pytest.raises(DataError, match=f"{tokens[-1]}.npz") as e:
        next(run)  # no frame comes out: the last file was checked before the first was scored
    assert what in str(e.value)


def test_eval_names_a_truncated_file_in_one_line_and_writes_nothing(ds, small_dataset, tmp_path):
    tokens = folder_with_last_broken(ds, tmp_path / "p", "truncated")
    js = tmp_path / "r.json"
    r = run_cli("occmodel", "eval", "--pred", tmp_path / "p", "--data", small_dataset, "--json", js)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and f"{tokens[-1]}.npz" in lines[-1] and "not a readable .npz" in lines[-1], r.stderr
    assert "Traceback" not in r.stderr and not js.exists()
    assert "eval val" not in r.stderr  # refused before the scoring's progress bar started


def test_pred_naming_a_file_says_it_is_a_file(ds, small_dataset, tmp_path):
    tokens = folder_with_last_broken(ds, tmp_path / "p", "none")
    r = run_cli("occmodel", "eval", "--pred", tmp_path / "p" / f"{tokens[0]}.npz", "--data", small_dataset)
    assert r.returncode == 2 and "is a file" in r.stderr and "folder" in r.stderr and "not found" not in r.stderr


def test_a_folder_of_another_split_is_not_offered_allow_missing(ds, small_dataset, tmp_path):
    folder = tmp_path / "train"
    folder.mkdir()
    for t in split_tokens(ds, "train"):
        np.savez_compressed(folder / f"{t}.npz", semantics=gt(ds, t))
    r = run_cli("occmodel", "eval", "--pred", folder, "--data", small_dataset)  # val asked, train given
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--allow-missing" not in r.stderr and "split" in r.stderr


def test_a_mistyped_sample_token_gets_the_nearest_token(ds, small_dataset, tmp_path):
    token = split_tokens(ds, "val")[1]
    typo = token[:10] + ("0" if token[10] != "0" else "1") + token[11:]
    r = run_cli("occviz", "scene", typo, "--dataroot", small_dataset, "--no-model", "--save", tmp_path / "x.rrd")
    assert r.returncode == 2 and f"did you mean {token}" in r.stderr, r.stderr

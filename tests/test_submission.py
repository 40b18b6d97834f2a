"""`occmodel submit`: the track's file written from a prediction folder holds, ray by ray, what the track's
kernel finds (re-derived in tests/openocc_util.py), and `--check` refuses each broken file with one line."""

from __future__ import annotations

import gzip
import pickle

import numpy as np
import pytest
from typer.testing import CliRunner

from occmodel.cli import app
from occmodel.data.nuscenes import NuScenes
from occmodel.eval import rayiou
from openocc_util import openocc_copy, directions, trace

N_DIRS = 14040


@pytest.fixture(scope="module")
def root(small_dataset, tmp_path_factory):
    return openocc_copy(small_dataset, tmp_path_factory.mktemp("openocc-sub") / "data")


@pytest.fixture(scope="module")
def ds(root):
    return NuScenes(root)


@pytest.fixture(scope="module")
def submitted(root, tmp_path_factory):
    """The submission written from the ground truth itself (openocc_v2/ is a per-scene prediction folder)."""
    out = tmp_path_factory.mktemp("sub") / "gt.gz"
    r = CliRunner().invoke(app, ["submit", "--data", str(root), "--pred", str(root / "openocc_v2"), "--out", str(out),
                                 "--team", "t", "--method", "m"])
    assert r.exit_code == 0, r.output
    with gzip.open(out, "rb") as f:
        return out, pickle.load(f)


def check(root, path):
    return CliRunner().invoke(app, ["submit", "--data", str(root), "--check", str(path)])


def rewrite(obj, path):
    with gzip.open(path, "wb") as f:
        pickle.dump(obj, f)
    return path


def test_a_submission_from_ground_truth_holds_each_rays_class_distance_and_flow(ds, submitted):
    _, obj = submitted
    val = [t for s in ds.split_scenes("val") for t in ds.sample_tokens(s)]
    assert set(obj["results"]) == set(val) and obj["team"] == "t" and obj["method"] == "m"
    tok = val[0]
    scene, _ = ds.resolve(tok)
    gt = ds.occ.load(scene.name, tok)
    entry = obj["results"][tok]
    origins = rayiou.dataset_origins(ds, tok)
    assert entry["pcd_cls"].shape == (len(origins) * N_DIRS,) and entry["pcd_cls"].dtype == np.uint8
    assert entry["pcd_dist"].dtype == np.float16 and entry["pcd_flow"].shape == (len(origins) * N_DIRS, 2)
    # the first origin's rays, in the reference's order (pitch-major, azimuth 0..359)
    found = [trace(gt.semantics, origins[0], d, 16) for d in directions()]
    cls = np.array([f[0] for f in found])
    dist = np.array([f[1] for f in found])
    flow = np.array([gt.flow[f[2]] if f[0] != 16 else (0.0, 0.0) for f in found])
    assert (entry["pcd_cls"][:N_DIRS] == cls).all()
    np.testing.assert_allclose(entry["pcd_dist"][:N_DIRS].astype(np.float64), dist, rtol=2 ** -11, atol=0)
    assert (entry["pcd_flow"][:N_DIRS].astype(np.float64) == flow).all()  # hand-made flows are exact in float16
    assert (cls != 16).sum() > 1000 and (np.abs(flow).sum(1) > 0).sum() > 10  # hits, and moving ones


def test_check_accepts_it_and_scores_it_against_the_local_ground_truth(root, submitted):
    r = check(root, submitted[0])
    assert r.exit_code == 0, r.output
    assert "valid for the" in r.output and "RayIoU 100.0, mAVE 0.000, Occ Score 100.0" in r.output


def refused(root, path, *expected):
    r = check(root, path)
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1 and "Traceback" not in r.output, r.output
    for e in expected:
        assert e in lines[0], lines[0]
    return lines[0]


def test_check_refuses_a_missing_token(root, submitted, tmp_path):
    obj = pickle.loads(pickle.dumps(submitted[1]))
    gone = sorted(obj["results"])[0]
    del obj["results"][gone]
    refused(root, rewrite(obj, tmp_path / "s.gz"), "have no entry in 'results'", gone)


def test_check_refuses_a_wrong_dtype(root, submitted, tmp_path):
    obj = pickle.loads(pickle.dumps(submitted[1]))
    tok = sorted(obj["results"])[0]
    obj["results"][tok]["pcd_dist"] = obj["results"][tok]["pcd_dist"].astype(np.float32)
    refused(root, rewrite(obj, tmp_path / "s.gz"), tok, "pcd_dist has dtype float32, expected float16")


def test_check_refuses_a_wrong_ray_count(root, submitted, tmp_path):
    obj = pickle.loads(pickle.dumps(submitted[1]))
    tok = sorted(obj["results"])[0]
    e = obj["results"][tok]
    n = len(e["pcd_cls"])
    e["pcd_cls"] = e["pcd_cls"][: n - N_DIRS]
    refused(root, rewrite(obj, tmp_path / "s.gz"), tok, f"pcd_cls holds {n - N_DIRS} rays, expected {n}")


def test_check_refuses_a_file_that_is_not_gzip(root, submitted, tmp_path):
    plain = tmp_path / "plain.gz"
    plain.write_bytes(pickle.dumps(submitted[1]))
    refused(root, plain, "not a gzip file")


def test_check_refuses_a_pickle_holding_code_without_running_it(root, tmp_path):
    import os

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.mkdir, (str(marker),))

    path = rewrite({"results": Payload()}, tmp_path / "evil.gz")
    refused(root, path, "mkdir", "not plain data")
    assert not marker.exists()

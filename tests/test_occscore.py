"""OpenOcc v2 scored as the occupancy-and-flow track scores it: RayIoU over 16 classes, mAVE over the
true-positive rays at 2 m, Occ Score; checked against the track's definition re-derived ray by ray
(tests/openocc_util.py), not against the vectorised code."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from occmodel.cli import app
from occmodel.classes import OPENOCC_V2_NAMES
from occmodel.data.labelsets import OPENOCC_V2
from occmodel.data.nuscenes import NuScenes
from occmodel.eval import rayiou
from occmodel.pipeline.evaluate import evaluate
from occmodel.runtime.errors import DataError
from openocc_util import add_openocc, oracle_scores

CAR = OPENOCC_V2_NAMES.index("car")


@pytest.fixture(scope="module")
def root(small_dataset, tmp_path_factory):
    """The small synthetic set with OpenOcc v2 ground truth (converted by name, hand-made flow) instead of gts/."""
    out = tmp_path_factory.mktemp("openocc") / "data"
    shutil.copytree(small_dataset, out, ignore=shutil.ignore_patterns("sweeps"))
    add_openocc(out)
    return out


@pytest.fixture(scope="module")
def ds(root):
    return NuScenes(root)


def frames_of(ds, split="val"):
    out = []
    for scene in ds.split_scenes(split):
        for tok in ds.sample_tokens(scene):
            out.append((scene, tok, ds.occ.load(scene, tok)))
    return out


def write_preds(folder, ds, change=lambda sem, flow: (sem, flow)):
    folder.mkdir(parents=True, exist_ok=True)
    for _, tok, gt in frames_of(ds):
        sem, flow = change(gt.semantics.copy(), gt.flow.copy())
        arrays = {"semantics": sem} if flow is None else {"semantics": sem, "flow": flow}
        np.savez_compressed(folder / f"{tok}.npz", **arrays)
    return folder


def perturbed(sem, flow):
    """Surfaces moved one voxel along x, cars relabelled trucks in one half, flows off by class-dependent amounts."""
    sem = np.roll(sem, 1, axis=0)
    flow = np.roll(flow, 1, axis=0)
    half = sem[:100]
    half[half == CAR] = OPENOCC_V2_NAMES.index("truck")
    flow[..., 0] += 0.25 * (sem % 3)
    flow[..., 1] -= 0.5 * (sem % 2)
    return sem, flow


def test_the_root_is_read_as_openocc_v2_and_says_so(ds, root, tmp_path):
    assert ds.occ.labels is OPENOCC_V2
    scene, tok, gt = frames_of(ds)[0]
    assert gt.flow.shape == (200, 200, 16, 2) and gt.semantics.max() <= 16
    assert gt.mask_camera.all()  # no visibility mask: every voxel counts
    both = tmp_path / "both"
    shutil.copytree(root, both)
    (both / "gts").mkdir()
    with pytest.raises(DataError, match=r"holds both gts/ \(Occ3D-nuScenes\) and openocc_v2/ \(OpenOcc v2\); pass --labels occ3d or --labels openocc-v2"):
        NuScenes(both)
    assert NuScenes(both, labels="openocc-v2").occ.labels is OPENOCC_V2


def test_ground_truth_as_prediction_scores_rayiou_1_mave_0_occscore_1(ds, tmp_path):
    res = evaluate(ds, pred=write_preds(tmp_path / "gt", ds), progress=False)
    assert res["rayiou"]["mean"] == 1.0 and res["mave"]["mave"] == 0.0 and res["occscore"] == 1.0
    assert set(res["rayiou"]["class"]) == set(OPENOCC_V2_NAMES[:16])  # 16 classes, no "others", free not scored
    assert res["mave"]["rays"] > 0


def test_flow_shifted_by_half_a_metre_per_second_scores_mave_half_and_occscore_095(ds, tmp_path):
    def shifted(sem, flow):
        flow[..., 0] += 0.5
        return sem, flow

    res = evaluate(ds, pred=write_preds(tmp_path / "shift", ds, shifted), progress=False)
    assert res["rayiou"]["mean"] == 1.0
    assert res["mave"]["mave"] == 0.5
    assert abs(res["occscore"] - 0.95) < 1e-12


def test_a_folder_without_flow_has_no_mave_and_no_occscore(ds, tmp_path):
    js = tmp_path / "e.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(ds.dataroot), "--pred", str(write_preds(tmp_path / "nf", ds, lambda s, f: (s, None))),
                                 "--json", str(js)])
    assert r.exit_code == 0, r.output
    got = json.loads(js.read_text())
    assert got["mave"]["mave"] is None and got["occscore"] is None and got["rayiou"]["mean"] == 1.0
    assert "hold no flow: mAVE and Occ Score are absent" in r.output


def test_scores_of_a_wrong_prediction_equal_the_per_ray_definition(ds):
    """One keyframe from one origin: RayIoU and mAVE of a prediction that is wrong in place, class and flow."""
    scene, tok, gt = frames_of(ds)[0]
    origins = rayiou.dataset_origins(ds, tok)[:1]
    sem, flow = perturbed(gt.semantics.copy(), gt.flow.copy())
    gl, gd = (x.numpy() for x in rayiou.cast(gt.semantics, origins, rayiou.ray_directions(), free=16))
    got = rayiou.score_frame(sem, gl, gd, origins, labels=OPENOCC_V2, pred_flow=flow, gt_volume=gt.semantics, gt_flow=gt.flow)
    from occmodel.eval.occscore import FlowErrors, occ_score

    acc, flows = rayiou.RayIoU(OPENOCC_V2), FlowErrors(OPENOCC_V2)
    acc.add_counts(*got.counts)
    flows.add_counts(*got.flow)
    want = oracle_scores([(gt.semantics, gt.flow, sem, flow, origins)], 16, OPENOCC_V2.flow_classes)
    assert 0.2 < want["rayiou"] < 0.95 and want["mave"] > 0.1  # the case is not trivial
    assert acc.result()["mean"] == pytest.approx(want["rayiou"], abs=1e-12)
    assert flows.result()["mave"] == pytest.approx(want["mave"], abs=1e-9)
    assert occ_score(acc.result()["mean"], flows.result()["mave"]) == pytest.approx(want["occscore"], abs=1e-9)


@pytest.mark.slow
def test_eval_of_a_wrong_folder_equals_the_per_ray_definition_over_the_split(ds, tmp_path):
    res = evaluate(ds, pred=write_preds(tmp_path / "wrong", ds, perturbed), progress=False)
    frames = []
    for scene, tok, gt in frames_of(ds):
        sem, flow = perturbed(gt.semantics.copy(), gt.flow.copy())
        frames.append((gt.semantics, gt.flow, sem, flow, rayiou.dataset_origins(ds, tok)))
    want = oracle_scores(frames, 16, OPENOCC_V2.flow_classes)
    assert res["rayiou"]["mean"] == pytest.approx(want["rayiou"], abs=1e-12)
    assert res["mave"]["mave"] == pytest.approx(want["mave"], abs=1e-9)
    assert res["occscore"] == pytest.approx(want["occscore"], abs=1e-9)

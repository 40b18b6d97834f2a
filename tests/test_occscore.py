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
from occmodel.data.labelsets import OCC3D, OPENOCC_V2
from occmodel.data.nuscenes import NuScenes
from occmodel.eval import rayiou
from occmodel.pipeline.evaluate import evaluate
from openocc_util import openocc_copy, oracle_scores

CAR = OPENOCC_V2_NAMES.index("car")


@pytest.fixture(scope="module")
def root(small_dataset, tmp_path_factory):
    """The small synthetic set with OpenOcc v2 ground truth (converted by name, hand-made flow) instead of gts/."""
    return openocc_copy(small_dataset, tmp_path_factory.mktemp("openocc") / "data")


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
    # both label sets side by side (as the releases are): Occ3D's unless --labels says otherwise, and the
    # reader knows the other is there so a command can say how to choose it
    assert NuScenes(both).occ.labels is OCC3D and NuScenes(both).occ.also == (OPENOCC_V2,)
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


def test_worst_by_mave_puts_the_largest_flow_error_first(ds, tmp_path):
    from occmodel.predictions.folders import DirectorySource
    from occviz.pipeline.ranking import rank_split

    order = [tok for _, tok, _ in frames_of(ds)]
    vals = [0.25 * (k + 1) for k in range(len(order))]
    shift = dict(zip(order, vals[1::2] + vals[0::2]))  # a known mAVE per frame, not in the split's order
    assert len(order) >= 3

    folder = tmp_path / "ranked"
    folder.mkdir()
    for _, tok, gt in frames_of(ds):
        flow = gt.flow.copy()
        flow[..., 1] += shift[tok]
        np.savez_compressed(folder / f"{tok}.npz", semantics=gt.semantics, flow=flow)
    ranking = rank_split(ds, "val", DirectorySource(folder, labels=OPENOCC_V2), by="mave", progress=False)
    assert [r.sample_token for r in ranking.frames] == sorted(order, key=lambda t: -shift[t])
    assert [r.score for r in ranking.frames] == sorted(shift.values(), reverse=True)
    by_occ = rank_split(ds, "val", DirectorySource(folder, labels=OPENOCC_V2), by="occscore", progress=False)
    assert [r.score for r in by_occ.frames] == pytest.approx([0.9 + 0.1 * max(1 - v, 0) for v in sorted(shift.values(), reverse=True)], abs=1e-12)


def test_predict_openocc_v2_maps_the_models_classes_by_name_and_says_once_it_writes_no_flow(small_dataset, tiny_checkpoint, tmp_path):
    from occmodel.classes import CLASS_NAMES

    runner = CliRunner()
    outs = {}
    for labels in ("occ3d", "openocc-v2"):
        outs[labels] = tmp_path / labels
        r = runner.invoke(app, ["predict", "--checkpoint", str(tiny_checkpoint), "--data", str(small_dataset), "--split", "val",
                                "--limit", "2", "--out", str(outs[labels]), "--labels", labels])
        assert r.exit_code == 0, r.output
    assert r.output.count("has no flow head") == 1
    by_name = np.array([OPENOCC_V2_NAMES.index(n) if n in OPENOCC_V2_NAMES else 16 for n in CLASS_NAMES])
    files = sorted(outs["occ3d"].glob("*.npz"))
    assert len(files) == 2
    for f in files:
        with np.load(f) as a, np.load(outs["openocc-v2"] / f.name) as b:
            assert b.files == ["semantics"]
            assert (b["semantics"] == by_name[a["semantics"]]).all()


def test_two_folders_compared_give_each_ones_mave_and_occscore_and_the_difference(ds, tmp_path):
    from occmodel.pipeline.frames import Scoring, frame_results, scene_items
    from occmodel.predictions.folders import DirectorySource
    from occviz.layers.summary import scene_summary

    def shifted(sem, flow):
        flow[..., 0] -= 0.5
        return sem, flow

    a = DirectorySource(write_preds(tmp_path / "a", ds), "gt", labels=OPENOCC_V2)
    b = DirectorySource(write_preds(tmp_path / "b", ds, shifted), "shifted", labels=OPENOCC_V2)
    scene = ds.split_scenes("val")[0]
    per_model = [[], []]
    for r in frame_results(ds, scene_items(ds, scene), [a, b], scoring=Scoring(rayiou=True)):
        for k in (0, 1):
            per_model[k].append((r.item.index, r.item.sample_token, r.scores[k].metrics))
    assert all(m["mave"] == 0.5 and abs(m["occscore"] - 0.95) < 1e-12 for _, _, m in per_model[1])
    text = scene_summary(scene, per_model[0], sources=[a, b], per_model=per_model)
    assert "| mAVE (m/s) | 0.000 | 0.500 | +0.500 |" in text
    assert "| Occ Score | 100.0 | 95.0 | -5.0 |" in text


def test_an_occ3d_prediction_scored_on_openocc_v2_is_one_line_naming_the_other_label_set(ds, tmp_path):
    def occ3d_free(sem, flow):
        sem[sem == 16] = 17  # Occ3D's free id
        return sem, None

    folder = write_preds(tmp_path / "o3", ds, occ3d_free)
    r = CliRunner().invoke(app, ["eval", "--data", str(ds.dataroot), "--pred", str(folder)])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert "class ids 0..17, expected 0..16 (OpenOcc v2, 16 = free); is it occ3d? pass --labels occ3d" in lines[-1]


def test_eval_of_two_openocc_folders_prints_and_writes_a_b_and_their_difference(root, ds, tmp_path):
    # `occmodel eval --pred A --pred B` on OpenOcc v2: ray figures only, mAVE in m/s beside them; the JSON's
    # sides are single evals of each folder, its difference B - A
    def shifted(sem, flow):
        flow[..., 0] -= 0.5
        return sem, flow

    a, b = write_preds(tmp_path / "a", ds), write_preds(tmp_path / "b", ds, shifted)
    js = tmp_path / "ab.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(root), "--pred", str(a), "--pred", str(b), "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "0.000 m/s" in r.output and "0.500 m/s" in r.output and "+0.500 m/s" in r.output
    doc = json.loads(js.read_text())
    assert doc["a"]["mave"]["mave"] == 0.0 and doc["b"]["mave"]["mave"] == 0.5
    assert doc["difference"]["occscore"] == pytest.approx(-0.05, abs=1e-12)
    assert "miou" not in doc["a"]  # no voxel figures on a label set scored by rays alone

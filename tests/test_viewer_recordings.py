"""`occviz export` and `occviz worst` write recordings whose model layers match the Predictor and
occmodel.eval.metrics frame by frame (read back from the .rrd files)."""

from __future__ import annotations

import numpy as np
import pytest

from occmodel.classes import CLASS_NAMES, FREE, NUM_SEMANTIC
from occmodel.data.nuscenes import NuScenes
from occmodel.eval.metrics import evaluation_mask, frame_metrics
from occviz.pipeline.ranking import Criterion
from rrdutil import Recording
from viewer_support import rank_rows, torch_threads
from conftest import refused_choice, run_cli

FRAMES = 2  # keyframes exported per scene: enough for "one row per frame", cheap on 2 cores
BASE = ["world/ego", "world/ego/cam_front", "world/ego/cam_front/image", "world/ego/cam_front/lidar", "world/ego/lidar",
        "world/ego/occ/gt", "world/ego/occ/mask_camera", "world/ego/occ/mask_lidar"]
MODEL = ["world/ego/occ/input", "world/ego/occ/pred", *(f"world/ego/occ/errors/{e}" for e in ("tp", "fp", "fn", "wrong_class")),
         "bev/pred", "bev/gt", "world/ego/cam_front/overlay/pred", "world/ego/cam_front/overlay/errors",
         "metrics/iou", "metrics/miou", "metrics/precision", "metrics/recall"]


def component(path: str) -> str:
    if path.startswith("world/ego/occ/"):
        return "VoxelGridMap:voxel_indices"
    if path.startswith("metrics/"):
        return "Scalars:scalars"
    if path in ("world/ego", "world/ego/cam_front"):
        return "Transform3D:translation"
    if path.endswith("/lidar"):
        return "Points3D:positions" if path == "world/ego/lidar" else "Points2D:positions"
    return "EncodedImage:blob"


@pytest.fixture(scope="module")
def exported(small_dataset, tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    r = run_cli("occviz", "export", "--dataroot", small_dataset, "--out", out, "--checkpoint", tiny_checkpoint, "--frames", FRAMES)
    assert r.returncode == 0, r.stderr
    return out, r


@pytest.fixture(scope="module")
def expected(small_dataset, tiny_predictor):
    """What the recordings must hold, computed here from the Predictor and occmodel.eval.metrics."""
    ds = NuScenes(small_dataset)
    out = {}
    for s in ds.scenes:
        for i, tok in enumerate(ds.sample_tokens(s.token)[:FRAMES]):
            frame = ds.frame(tok, index=i)
            with torch_threads(1):
                pred = tiny_predictor.predict(frame)
            mask = evaluation_mask(frame)
            out[(s.name, i)] = (frame, pred, mask, frame_metrics(pred.labels, frame.gt.semantics, mask))
    return ds, out


def test_export_writes_one_recording_per_scene_and_no_partial_files(exported, small_dataset):
    out, r = exported
    names = sorted(s.name for s in NuScenes(small_dataset).scenes)
    assert sorted(p.stem for p in out.glob("*.rrd")) == names
    assert not list(out.glob(".*partial"))
    for n in names:
        assert f"{n}.rrd" in r.stdout


def test_every_path_has_one_row_per_frame(exported, expected, tiny_predictor):
    out, _ = exported
    ds, _ = expected
    for s in ds.scenes:
        rec = Recording(out / f"{s.name}.rrd")
        levels = [f"world/ego/occ/levels/{k}/{part}" for k in range(tiny_predictor.decoder_depth) for part in ("generated", "kept", "pruned")]
        for path in BASE + MODEL + levels:
            assert rec.frames(path, component(path)) == list(range(FRAMES)), path
        assert rec.rows("summary", "TextDocument:text"), "the scene summary is missing"
        assert any(p.startswith("metrics/class/") for p in rec.paths)


def test_decoder_levels_equal_the_predictors_depth(exported, expected, tiny_predictor):
    out, _ = exported
    ds, _ = expected
    for s in ds.scenes:
        rec = Recording(out / f"{s.name}.rrd")
        ks = sorted({int(p.split("/")[4]) for p in rec.paths if p.startswith("world/ego/occ/levels/")})
        assert ks == list(range(tiny_predictor.decoder_depth))


def test_prediction_voxels_are_the_predictors_non_free_voxels(exported, expected):
    out, _ = exported
    ds, exp = expected
    for s in ds.scenes:
        rec = Recording(out / f"{s.name}.rrd")
        for t, ijk in rec.rows("world/ego/occ/pred", "VoxelGridMap:voxel_indices"):
            _, pred, _, _ = exp[(s.name, t)]
            want = np.argwhere(pred.labels != FREE)
            assert len(ijk) == len(want) > 0
            assert set(map(tuple, np.asarray(ijk).tolist())) == set(map(tuple, want.tolist()))


def test_errors_partition_the_masked_voxels(exported, expected):
    out, _ = exported
    ds, exp = expected
    for s in ds.scenes:
        rec = Recording(out / f"{s.name}.rrd")
        n = {e: dict(rec.rows(f"world/ego/occ/errors/{e}", "VoxelGridMap:voxel_indices")) for e in ("tp", "fp", "fn", "wrong_class")}
        for t in range(FRAMES):
            frame, pred, mask, _ = exp[(s.name, t)]
            gt_occ = (frame.gt.semantics != FREE) & mask
            pred_occ = (pred.labels != FREE) & mask
            assert len(n["tp"][t]) + len(n["fn"][t]) == int(gt_occ.sum())
            assert len(n["tp"][t]) + len(n["fp"][t]) == int(pred_occ.sum())
            assert len(n["wrong_class"][t]) <= len(n["tp"][t])


def test_metric_scalars_equal_occmodel_metrics(exported, expected):
    out, _ = exported
    ds, exp = expected
    for s in ds.scenes:
        rec = Recording(out / f"{s.name}.rrd")
        for t in range(FRAMES):
            m = exp[(s.name, t)][3]
            for key in ("iou", "miou", "precision", "recall"):
                got = dict(rec.rows(f"metrics/{key}", "Scalars:scalars"))[t]
                assert got[0] == pytest.approx(m[key], abs=1e-6), key
            logged = {p.split("/")[-1]: dict(rec.rows(p, "Scalars:scalars")).get(t) for p in rec.paths if p.startswith("metrics/class/")}
            logged = {k: v for k, v in logged.items() if v is not None}
            scored = {CLASS_NAMES[c]: m["class_iou"][c] for c in range(NUM_SEMANTIC) if np.isfinite(m["class_iou"][c])}
            assert set(logged) == set(scored)
            for name, v in scored.items():
                assert logged[name][0] == pytest.approx(v, abs=1e-6), name


# --- worst -----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_worst_records_the_lowest_miou_frames_in_rank_order(small_dataset, tiny_checkpoint, tiny_predictor, tmp_path):
    ds = NuScenes(small_dataset)
    val = [(name, i, tok) for name in ds.split_scenes("val") for i, tok in enumerate(ds.sample_tokens(name))]
    scores = []
    for name, i, tok in val:
        f = ds.frame(tok, index=i)
        with torch_threads(1):
            labels = tiny_predictor.predict(f).labels
        scores.append(frame_metrics(labels, f.gt.semantics, evaluation_mask(f))["miou"])
    top = 2
    out = tmp_path / "worst.rrd"
    r = run_cli("occviz", "worst", "--dataroot", small_dataset, "--split", "val", "--top", top, "--out", out, "--checkpoint", tiny_checkpoint)
    assert r.returncode == 0, r.stderr
    recorded = rank_rows(out, "metrics/miou", "Scalars:scalars")
    assert [rk for rk, _ in recorded] == list(range(1, top + 1))
    assert [v[0] for _, v in recorded] == pytest.approx(sorted(scores)[:top], abs=1e-6)
    # every layer of each ranked frame, on the rank timeline
    for entity in ["world/ego/occ/pred", "world/ego/occ/levels/0/pruned", "world/ego/cam_front/image", "world/ego/occ/errors/fn"]:
        assert [rk for rk, _ in rank_rows(out, entity, component(entity))] == list(range(1, top + 1)), entity
    # the printed ranking names the worst frame's sample token first
    worst_tok = val[int(np.argmin(scores))][2]
    lines = [ln for ln in r.stdout.splitlines() if worst_tok in ln]
    assert lines and lines[0].split()[0] == "1", r.stdout
    summary = Recording(out).rows("summary", "TextDocument:text")[0][1]
    summary = summary[0] if isinstance(summary, list) else summary
    assert worst_tok in summary and "rank" in summary


def test_criterion_ranks_by_one_class_and_rejects_unknown_names():
    m = {"miou": 0.5, "class_iou": [float("nan")] * NUM_SEMANTIC}
    m["class_iou"][CLASS_NAMES.index("car")] = 0.25
    assert Criterion.parse("class:car").score(m) == 0.25
    assert Criterion.parse("miou").score(m) == 0.5
    assert np.isnan(Criterion.parse("class:bus").score(m))  # not in the frame: not rankable
    with pytest.raises(Exception, match="unknown class 'cars'"):
        Criterion.parse("class:cars")


def test_worst_and_export_bad_input_is_one_line(small_dataset, tiny_checkpoint, tmp_path):
    a_file = tmp_path / "taken"
    a_file.write_text("x")
    cases = [
        (["worst", "--dataroot", small_dataset, "--by", "class:cars", "--out", tmp_path / "w.rrd", "--checkpoint", tiny_checkpoint], "unknown class"),
        (["export", "--dataroot", small_dataset, "--out", a_file, "--no-model"], "is a file"),
        (["export", "scene-9999", "--dataroot", small_dataset, "--out", tmp_path / "e", "--no-model"], "not a scene token"),
        (["export", "--dataroot", small_dataset, "--out", tmp_path / "e", "--checkpoint", tmp_path / "nope.safetensors"], "not found"),
    ]
    for args, message in cases:
        r = run_cli("occviz", *args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert message in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    refused_choice(run_cli("occviz", "worst", "--dataroot", small_dataset, "--split", "test", "--out", tmp_path / "w.rrd",
                           "--checkpoint", tiny_checkpoint), "--split", "test", "train", "val")
    assert not (tmp_path / "w.rrd").exists()


@pytest.mark.slow
def test_bench_scene_reports_the_time_split_and_switch_latency(small_dataset, tiny_checkpoint):
    r = run_cli("occviz", "bench", "scene", "--dataroot", small_dataset, "--frames", 2, "--viser-frames", 2, "--checkpoint", tiny_checkpoint)
    assert r.returncode == 0, r.stderr
    figures = {ln.split("|")[1].strip(): ln.split("|")[2].strip() for ln in r.stdout.splitlines() if ln.count("|") >= 3}
    assert figures["keyframes"] == "2"
    split = [float(figures[k].split()[0]) for k in ("load (files)", "model inference (Predictor.predict)",
                                                     "layers from the prediction (errors, BEV, overlays, metrics)", "logging to Rerun")]
    wall = float(figures["wall time"].split()[0])
    assert all(v >= 0 for v in split) and sum(split) <= wall + 0.1
    assert float(figures[".rrd size per frame"].split()[0]) > 0
    assert figures["cached frame, all layers"].endswith("ms")


def test_ranking_then_recording_the_worst_runs_the_model_once_per_frame(small_dataset, tiny_predictor, tmp_path):
    from collections import Counter

    from occmodel.predictions.sources import ModelSource
    from occviz.pipeline.ranking import rank_split, write_worst

    class Counting(ModelSource):
        def __init__(self, predictor):
            super().__init__(predictor)
            self.calls = Counter()

        def predict(self, frame):
            self.calls[frame.sample_token] += 1
            return super().predict(frame)

    ds = NuScenes(small_dataset)
    source = Counting(tiny_predictor)
    with torch_threads():
        ranking = rank_split(ds, "val", source, progress=False, keep=2)
        stats = write_worst(ds, ranking, 2, tmp_path / "worst.rrd", source, progress=False)
    scored = [t for s in ds.split_scenes("val") for t in ds.sample_tokens(s) if ds.has_gt(t)]
    assert stats.frames == 2 and sorted(source.calls) == sorted(scored)
    assert set(source.calls.values()) == {1}  # the worst frames were recorded from what ranking computed
    assert [r for r, _ in rank_rows(tmp_path / "worst.rrd", "world/ego/occ/pred", "VoxelGridMap:voxel_indices")] == [1, 2]


def test_worst_by_rayiou_ranks_by_each_frames_own_rayiou_and_records_its_rays(small_dataset, tiny_predictor, tmp_path):
    from collections import Counter

    from occmodel.eval import ray_cache
    from occmodel.eval.rayiou import RayIoU, dataset_origins, score_prediction
    from occmodel.predictions.sources import ModelSource
    from occviz.layers import names
    from occviz.pipeline.ranking import ranking_markdown, rank_split, write_worst

    class Keeping(ModelSource):  # counts the model's runs and keeps what it predicted, for the oracle
        def __init__(self, predictor):
            super().__init__(predictor)
            self.calls, self.labels = Counter(), {}

        def predict(self, frame):
            self.calls[frame.sample_token] += 1
            p = super().predict(frame)
            self.labels[frame.sample_token] = np.array(p.labels, copy=True)
            return p

    ds = NuScenes(small_dataset)
    source = Keeping(tiny_predictor)
    with torch_threads():
        ranking = rank_split(ds, "val", source, by="rayiou", progress=False, keep=2)
        stats = write_worst(ds, ranking, 2, tmp_path / "worst.rrd", source, progress=False)
    # the oracle: each frame's RayIoU from its own counts, cast here against the cached GT rays
    own = {}
    for tok, labels in source.labels.items():
        acc = RayIoU()
        acc.add_counts(*score_prediction(labels, *ray_cache.gt_rays(ds, tok), dataset_origins(ds, tok)))
        own[tok] = acc.result()["mean"]
    order = list(source.labels)  # the split's order: ties keep it
    want = sorted((t for t in order if own[t] is not None), key=lambda t: (own[t], order.index(t)))
    assert [r.sample_token for r in ranking.frames] == want and ranking.criterion.label == "RayIoU"
    assert [r.score for r in ranking.frames] == pytest.approx([own[t] for t in want], abs=1e-12)
    assert ranking.unscored == sum(own[t] is None for t in order)
    # the kept results carry their rays, and recording them did not run the model again
    assert all(r.scores[0].rays is not None for r in ranking.kept.values())
    assert stats.frames == 2 and set(source.calls.values()) == {1}
    for layer in names.RAY_LAYERS:
        assert [rk for rk, _ in rank_rows(tmp_path / "worst.rrd", names.points_path(layer), "Points3D:positions")] == [1, 2], layer
    assert "by RayIoU" in ranking_markdown(ranking, 2) and "| RayIoU % |" in ranking_markdown(ranking, 2)


def test_criterion_rayiou_is_the_frames_mean_and_undefined_without_rays():
    c = Criterion.parse("rayiou")
    assert c.label == "RayIoU" and c.scoring.rayiou and not Criterion.parse("miou").scoring.rayiou
    assert c.score({"miou": 0.5, "rayiou": {"mean": 0.125}}) == 0.125
    assert np.isnan(c.score({"miou": 0.5, "rayiou": {"mean": None}})) and np.isnan(c.score({"miou": 0.5}))

"""Prediction folders drive the viewer like the model does: `occviz scene/export/worst --pred`, sessions
with `[model] pred`, two folders compared (compare/* layers, per-model metrics, summary table), and the
Viser model selector. Oracle: predictions hand-made from the ground truth (GT itself; GT with one class
erased), whose errors and IoU are known without the code under test."""

from __future__ import annotations

import numpy as np
import pytest

from occmodel.classes import CLASS_NAMES, FREE
from occmodel.data.nuscenes import NuScenes
from occmodel.eval.metrics import evaluation_mask
from rrdutil import Layout, Recording
from viewer_support import rank_rows
from conftest import refused_choice, run_cli

VAL = "scene-0002"  # the small dataset's val scene (annotations.json of the synthetic generator)


@pytest.fixture(scope="module")
def ds(small_dataset):
    return NuScenes(small_dataset)


@pytest.fixture(scope="module")
def frames(ds):
    return [ds.frame(t, index=i) for i, t in enumerate(ds.sample_tokens(VAL))]


@pytest.fixture(scope="module")
def erased(frames):
    """The class most often occupied inside the evaluation masks of the val scene: B erases it."""
    counts = np.zeros(18, np.int64)
    for f in frames:
        counts += np.bincount(f.gt.semantics[evaluation_mask(f)], minlength=18)
    counts[FREE] = 0
    return int(np.argmax(counts))


def write_dirs(root, frames, erased):
    """A = GT in the occ3d layout; B = GT with class ``erased`` set free, in the per-scene layout."""
    a, b = root / "a", root / "b"
    a.mkdir(parents=True, exist_ok=True)
    for f in frames:
        np.savez_compressed(a / f"{f.sample_token}.npz", semantics=f.gt.semantics)
        sem = f.gt.semantics.copy()
        sem[sem == erased] = FREE
        (b / f.scene_name / f.sample_token).mkdir(parents=True, exist_ok=True)
        np.savez_compressed(b / f.scene_name / f.sample_token / "labels.npz", semantics=sem)
    return a, b


@pytest.fixture(scope="module")
def dirs(tmp_path_factory, frames, erased):
    return write_dirs(tmp_path_factory.mktemp("preds"), frames, erased)


@pytest.fixture(scope="module")
def compared(small_dataset, dirs, tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp") / "cmp.rrd"
    a, b = dirs
    r = run_cli("occviz", "scene", VAL, "--dataroot", small_dataset, "--pred", a, "--pred", b, "--pred-name", "perfect",
               "--pred-name", "erased", "--save", out)
    assert r.returncode == 0, r.stderr
    assert "occ3d layout" in r.stderr and "per-scene layout" in r.stderr  # says which layout it found
    return Recording(out)


def summary_of(rec) -> str:
    text = rec.rows("summary", "TextDocument:text")[0][1]
    return text[0] if isinstance(text, list) else text


def idx(rows):
    return [{tuple(v) for v in ijk} for _, ijk in rows]


def test_one_folder_drives_prediction_errors_metrics_and_says_it_has_no_levels(small_dataset, dirs, frames, tmp_path):
    out = tmp_path / "a.rrd"
    r = run_cli("occviz", "scene", VAL, "--dataroot", small_dataset, "--pred", dirs[0], "--save", out)
    assert r.returncode == 0, r.stderr
    rec = Recording(out)
    for path in ("world/ego/occ/pred", "world/ego/occ/errors/tp", "bev/pred", "bev/gt", "world/ego/cam_front/overlay/pred",
                 "world/ego/cam_front/overlay/errors", "metrics/miou", "summary"):
        assert path in rec.paths, path
    assert not any(p.startswith(("world/ego/occ/levels", "world/ego/occ/input")) for p in rec.paths)
    pred = idx(rec.rows("world/ego/occ/pred", "VoxelGridMap:voxel_indices"))
    for f, got in zip(frames, pred):
        assert got == {tuple(v) for v in np.argwhere(f.gt.semantics != FREE)}
    for e in ("fp", "fn", "wrong_class"):
        assert all(len(v) == 0 for _, v in rec.rows(f"world/ego/occ/errors/{e}", "VoxelGridMap:voxel_indices")), e
    assert [v for _, v in rec.rows("metrics/miou", "Scalars:scalars")] == [[1.0]] * len(frames)
    summary = summary_of(rec)
    assert "no decoder levels" in summary and "occ3d layout" in summary


def test_comparison_layers_say_where_each_model_is_right(compared, frames, erased):
    a_only = idx(compared.rows("world/ego/occ/compare/a_right_b_wrong", "VoxelGridMap:voxel_indices"))
    for f, got in zip(frames, a_only):
        want = {tuple(v) for v in np.argwhere((f.gt.semantics == erased) & evaluation_mask(f))}
        assert got == want and want
    for name in ("b_right_a_wrong", "both_wrong"):
        assert all(len(v) == 0 for _, v in compared.rows(f"world/ego/occ/compare/{name}", "VoxelGridMap:voxel_indices")), name
    b_fn = idx(compared.rows("world/ego/occ/models/erased/errors/fn", "VoxelGridMap:voxel_indices"))
    assert b_fn == a_only  # B's misses are exactly the erased class inside the mask
    assert [v for _, v in compared.rows("metrics/miou", "Scalars:scalars")] == [[1.0]] * len(frames)
    b_class = compared.rows(f"metrics/models/erased/class/{CLASS_NAMES[erased]}", "Scalars:scalars")
    assert [v for _, v in b_class] == [[0.0]] * len(frames)
    assert "world/ego/cam_front/overlay/models/erased/errors" in compared.paths


def test_comparison_draws_the_second_models_errors_on_every_camera_in_its_own_grid(compared):
    grid = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]  # the order
    for ch in grid:
        for name in ("pred", "errors"):
            assert f"world/ego/{ch.lower()}/overlay/models/erased/{name}" in compared.paths, (ch, name)
    columns, views = Layout(compared.path).grid("Errors erased on images")
    assert columns == 3
    assert [contents for _, _, contents in views] == [[f"world/ego/{ch.lower()}/overlay/models/erased/errors"] for ch in grid]


def test_comparison_summary_tables_iou_of_a_b_and_the_difference(compared, erased):
    summary = summary_of(compared)
    assert "A = perfect" in summary and "B = erased" in summary
    assert f"| {CLASS_NAMES[erased]} | 100.0 | 0.0 | -100.0 |" in summary


def test_worst_ranks_by_the_folder(small_dataset, ds, frames, tmp_path):
    # GT everywhere except one frame predicted all free: that frame is the worst.
    folder = tmp_path / "p"
    folder.mkdir()
    bad = frames[1].sample_token
    for f in frames:
        sem = np.full_like(f.gt.semantics, FREE) if f.sample_token == bad else f.gt.semantics
        np.savez(folder / f"{f.sample_token}.npz", sem)
    out = tmp_path / "w.rrd"
    r = run_cli("occviz", "worst", "--dataroot", small_dataset, "--pred", folder, "--top", 2, "--out", out)
    assert r.returncode == 0, r.stderr
    ranks = rank_rows(out, "metrics/miou", "Scalars:scalars")
    assert ranks[0] == (1, [0.0]) and ranks[1] == (2, [1.0])
    assert bad in r.stdout  # the printed ranking names it
    assert "no decoder levels" in summary_of(Recording(out))


def test_export_refuses_a_folder_missing_frames_and_writes_nothing(small_dataset, dirs, tmp_path):
    out = tmp_path / "out"
    r = run_cli("occviz", "export", "--dataroot", small_dataset, "--pred", dirs[0], "--out", out)  # train scene not covered
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()[-1:]) == 1
    assert "have no prediction" in r.stderr and "scene-0001" in r.stderr
    assert not out.exists() or not list(out.iterdir())


def test_a_bad_prediction_file_stops_the_recording_with_one_line(small_dataset, frames, tmp_path):
    folder = tmp_path / "p"
    folder.mkdir()
    for f in frames:
        np.savez(folder / f"{f.sample_token}.npz", semantics=f.gt.semantics)
    np.savez(folder / f"{frames[2].sample_token}.npz", semantics=f.gt.semantics.astype(np.float32))
    out = tmp_path / "x.rrd"
    r = run_cli("occviz", "scene", VAL, "--dataroot", small_dataset, "--pred", folder, "--save", out)
    assert r.returncode == 2 and f"{frames[2].sample_token}.npz" in r.stderr and "dtype float32" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists() and not list(tmp_path.glob(".x.rrd*"))


def test_pred_options_that_contradict_are_refused(small_dataset, dirs, tmp_path):
    for extra, what in ((["--no-model"], "--no-model and --pred"), (["--pred", dirs[0], "--pred", dirs[1]], "at most two")):
        r = run_cli("occviz", "scene", VAL, "--dataroot", small_dataset, "--pred", dirs[0], *extra, "--save", tmp_path / "x.rrd")
        assert r.returncode == 2 and what in r.stderr, r.stderr


def test_precision_options_that_cannot_apply_are_refused(small_dataset, dirs, tmp_path):
    for extra, what in ((["--no-model"], "with --no-model none runs"), (["--pred", dirs[0]], "with --pred none runs"),
                        ([], None)):
        prec = "fp16" if not extra else "bf16"
        r = run_cli("occviz", "scene", VAL, "--dataroot", small_dataset, "--precision", prec, *extra, "--save", tmp_path / "x.rrd")
        if what is None:
            refused_choice(r, "--precision", prec, "fp32", "bf16")
        else:
            assert r.returncode == 2 and what in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert not (tmp_path / "x.rrd").exists()


def test_the_viewer_runs_the_model_at_the_precision_asked_for():
    import torch

    from occmodel.model.predictor import DTYPES
    from occmodel.runtime.choices import Precision
    from occviz.pipeline.sources import open_sources

    assert set(DTYPES) == set(Precision)  # every choice the command lines offer has its arithmetic
    (src,) = open_sources(precision="bf16")
    assert src.predictor.net.semantic.head.weight.dtype == torch.bfloat16


def test_a_session_with_model_pred_records_the_folder(small_dataset, dirs, tmp_path):
    a, b = dirs
    toml = tmp_path / "s.toml"
    toml.write_text(f'[data]\nsource = "folder"\ndataroot = "{small_dataset}"\n[select]\nscenes = ["{VAL}"]\n'
                    f'[model]\npred = ["{a}", "{b}"]\npred_names = ["perfect", "erased"]\n'
                    f'[view]\nbackend = "rerun"\nlayers = ["pred", "compare"]\n[output]\ndir = "{tmp_path / "rec"}"\n')
    r = run_cli("occviz", "session", toml)
    assert r.returncode == 0, r.stderr
    rec = Recording(tmp_path / "rec" / f"{VAL}.rrd")
    occ = {p for p in rec.paths if p.startswith("world/ego/occ/")}
    assert occ == {"world/ego/occ/pred", "world/ego/occ/models/erased/pred", *(f"world/ego/occ/compare/{c}" for c in
                   ("a_right_b_wrong", "b_right_a_wrong", "both_wrong"))}
    bad = tmp_path / "bad.toml"
    bad.write_text(toml.read_text().replace("[model]\n", '[model]\ncheckpoint = "x.safetensors"\n'))
    r = run_cli("occviz", "session", bad)
    assert r.returncode == 2 and "model.pred and model.checkpoint" in r.stderr


def test_viser_model_selector_switches_prediction_and_iou(ds, dirs, erased):
    from occmodel.predictions.folders import DirectorySource
    from occviz.pipeline.show import viser_app
    from occviz.sinks.viser.frames import select
    from occviz.sinks.viser.probe import ViserProbe

    a, b = dirs
    app = viser_app(ds, VAL, [DirectorySource(a, "perfect"), DirectorySource(b, "erased")], host="127.0.0.1", port=0)
    app.serve()
    try:
        assert {f"compare/{c}" for c in ("a_right_b_wrong", "b_right_a_wrong", "both_wrong")} <= set(app.toggles)
        assert "input" not in app.toggles and not any(k.startswith("levels/") for k in app.toggles)
        with ViserProbe("127.0.0.1", app.server.get_port()) as probe:
            assert probe.wait_for(lambda pb: pb.replayed, 20)
            f = ds.frame(ds.sample_tokens(VAL)[0], index=0)
            n_gt = int((f.gt.semantics != FREE).sum())
            n_b = int(((f.gt.semantics != FREE) & (f.gt.semantics != erased)).sum())
            assert probe.wait_for(lambda pb: "/occ/pred" in pb.nodes and pb.nodes["/occ/pred"].instances == n_gt, 30)
            assert "| mIoU | 100.0 |" in app.iou_table.content
            probe.set_gui_value("model", "erased")  # as the page sends it
            assert probe.wait_for(lambda pb: pb.nodes["/occ/pred"].instances == n_b, 30), probe.snapshot()["/occ/pred"]
            assert app.wait_idle(30)
            assert f"| {CLASS_NAMES[erased]} | 0.0 |" in app.iou_table.content
            assert len(select(app.frame(0), "compare/a_right_b_wrong")) > 0
        assert app.errors == []
    finally:
        app.stop()


def test_tokens_the_dataset_does_not_know_are_reported(small_dataset, frames, tmp_path):
    folder = tmp_path / "p"
    folder.mkdir()
    for f in frames:
        np.savez(folder / f"{f.sample_token}.npz", semantics=f.gt.semantics)
    np.savez(folder / f"{'f' * 32}.npz", semantics=frames[0].gt.semantics)
    r = run_cli("occviz", "scene", VAL, "--dataroot", small_dataset, "--pred", folder, "--save", tmp_path / "x.rrd")
    assert r.returncode == 0, r.stderr
    assert "1 predictions for sample tokens" in r.stderr and "f" * 32 in r.stderr


def test_the_layer_vocabulary_treats_the_second_model_like_the_first():
    from occviz.layers.names import is_masked, is_model_layer, known_layer, layer_predicate, prefixed

    assert prefixed("pred", "b") == "models/b/pred" and prefixed("bev/pred", "b") == "bev/models/b/pred"
    assert prefixed("metrics/class/car", "b") == "metrics/models/b/class/car" and prefixed("pred", None) == "pred"
    keep = layer_predicate(["pred", "compare"])
    assert keep("pred") and keep("models/b/pred") and keep("compare/both_wrong")
    assert not keep("errors/fp") and not keep("models/b/errors/fp") and not keep("gt")
    assert is_masked("models/b/errors/fn") and is_masked("compare/a_right_b_wrong") and not is_masked("levels/0/kept")
    assert is_model_layer("overlay/errors") and not is_model_layer("bev/gt") and not is_model_layer("compare/both_wrong")
    assert known_layer("compare/both_wrong") and known_layer("compare") and not known_layer("compare/sometimes")


def test_occviz_scene_serves_a_comparison_in_viser(small_dataset, dirs):
    from occviz.sinks.viser.probe import ViserProbe
    from viewer_support import start_serving, stop

    a, b = dirs
    proc, port = start_serving("scene", VAL, "--dataroot", small_dataset, "--backend", "viser", "--port", 0,
                               "--pred", a, "--pred", b, "--pred-name", "perfect", "--pred-name", "erased")
    try:
        with ViserProbe("127.0.0.1", port) as probe:
            assert probe.wait_for(lambda pb: pb.replayed and "/occ/pred" in pb.nodes, 60)
            probe.gui_uuid("model")  # the selector is on the page
            probe.gui_uuid("A right, B wrong")  # and the comparison layers
    finally:
        assert stop(proc) == 0


def test_a_folder_written_by_predict_records_what_the_checkpoint_records(small_dataset, tiny_checkpoint, tmp_path):
    out = tmp_path / "pred"
    r = run_cli("occmodel", "predict", "--checkpoint", tiny_checkpoint, "--data", small_dataset, "--out", out, "--format", "per-scene")
    assert r.returncode == 0, r.stderr
    recs = {}
    for how, args in (("model", ["--checkpoint", tiny_checkpoint]), ("folder", ["--pred", out])):
        path = tmp_path / f"{how}.rrd"
        r = run_cli("occviz", "scene", VAL, "--dataroot", small_dataset, *args, "--save", path)
        assert r.returncode == 0, r.stderr
        recs[how] = Recording(path)
    # where the false negatives were lost needs the model's decoder levels: a folder has none (occviz.layers.attribution)
    traced = [p for p in recs["model"].paths if p.startswith(("world/ego/occ/errors/fn/", "metrics/levels/"))]
    assert traced and not [p for p in recs["folder"].paths if p.startswith(("world/ego/occ/errors/fn/", "metrics/levels/"))]
    shared = [p for p in recs["model"].paths if p.startswith(("world/ego/occ/pred", "world/ego/occ/errors/", "metrics/", "bev/"))
              and p not in traced]
    assert len(shared) > 8
    for p in shared:
        comp = "VoxelGridMap:voxel_indices" if p.startswith("world/") else "Scalars:scalars" if p.startswith("metrics/") else "EncodedImage:blob"
        assert recs["folder"].rows(p, comp) == recs["model"].rows(p, comp), p


def test_viser_iou_panel_shows_each_models_rayiou_with_the_selector(ds, frames, dirs, erased):
    from occmodel.eval import ray_cache
    from occmodel.eval.rayiou import RayIoU, dataset_origins, score_prediction
    from occmodel.predictions.folders import DirectorySource
    from occviz.pipeline.show import viser_app

    # the oracle: each model's labels (GT; GT with a class erased) cast here against the cached GT rays
    want = {}
    for name, erase in (("perfect", None), ("erased", erased)):
        scene, first = RayIoU(), None
        for f in frames:
            sem = f.gt.semantics.copy()
            if erase is not None:
                sem[sem == erase] = FREE
            counts = score_prediction(sem, *ray_cache.gt_rays(ds, f.sample_token), dataset_origins(ds, f.sample_token))
            scene.add_counts(*counts)
            if first is None:
                first = RayIoU()
                first.add_counts(*counts)
        want[name] = (first.result(), scene.result())
    assert want["perfect"][1]["mean"] == pytest.approx(1.0) and want["erased"][1]["mean"] < 1.0

    def rows(frame, scene):
        pct = lambda v: f"{100 * v:.1f}"  # noqa: E731
        return [f"| RayIoU | {pct(frame['mean'])} | {pct(scene['mean'])} |",
                *(f"| RayIoU@{t} | {pct(frame['at'][t])} | {pct(scene['at'][t])} |" for t in ("1", "2", "4"))]

    a, b = dirs
    app = viser_app(ds, VAL, [DirectorySource(a, "perfect"), DirectorySource(b, "erased")], host="127.0.0.1", port=0)
    app.serve()
    try:
        for i in app.indices:
            app.frame(i)  # every frame scored: the scene column sums the whole scene
        app.show_frame(0)
        for name in ("perfect", "erased"):
            app.model_choice.value = name
            assert app.wait_idle(30)
            app.refresh()
            content = app.iou_table.content
            assert all(r in content for r in rows(*want[name])), (name, content)
        assert app.errors == []
    finally:
        app.stop()

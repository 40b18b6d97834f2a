"""Session files: the shipped ones run (with overrides that keep the run short), broken ones fail with
one message naming the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from occmodel.data.nuscenes import NuScenes
from occviz.sessions import SessionError, load_session, parse_session, run_session
from occviz.sinks.viser.probe import ViserProbe
from rrdutil import Recording
from viewer_support import rank_rows, start_session, stop
from conftest import refused_choice, run_cli

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "sessions" / "demo.toml"
REVIEW = REPO / "sessions" / "failure_review.toml"


def test_shipped_sessions_are_valid():
    demo, review = load_session(DEMO), load_session(REVIEW)
    assert demo.backend == "viser" and demo.dataroot is None and demo.scenes == "first"
    assert review.backend == "rerun" and review.worst.split == "val" and review.worst.night_only
    assert review.out_dir == Path("recordings/failure_review")


@pytest.mark.slow
def test_demo_session_serves_its_layers_and_mask_mode(small_dataset, tiny_checkpoint):
    proc, port = start_session(DEMO, "--dataroot", small_dataset, "--frames", 2, "--port", 0, "--checkpoint", tiny_checkpoint)
    try:
        with ViserProbe("127.0.0.1", port) as probe:
            assert probe.wait_for(lambda pb: {"/cam_front", "/occ/pred"} <= {k for k, v in pb.nodes.items() if v.visible}, 120)
            shown = {k for k, v in probe.snapshot().items() if v.visible}
            assert "/occ/gt" not in shown and "/lidar" not in shown  # the session lists camera, pred, errors
            assert probe.gui[probe.gui_uuid("mask mode")].value == "camera-visible"
            assert probe.gui[probe.gui_uuid("frame")].props["max"] == 1  # --frames 2
    finally:
        assert stop(proc) == 0


@pytest.mark.slow
def test_failure_review_session_records_the_worst_night_frames(small_dataset, tiny_checkpoint, tmp_path):
    r = run_cli("occviz", "session", REVIEW, "--dataroot", small_dataset, "--top", 1, "--out", tmp_path, "--checkpoint", tiny_checkpoint)
    assert r.returncode == 0, r.stderr
    path = tmp_path / "failure_review.rrd"
    assert path.is_file() and f"rerun {path}" in r.stdout.replace("\n", "")
    rec = Recording(path)
    summary = rec.rows("summary", "TextDocument:text")[0][1]
    summary = summary[0] if isinstance(summary, list) else summary
    ds = NuScenes(small_dataset)
    night = [s.name for s in ds.scenes if s.is_night and s.name in ds.split_scenes("val")]
    assert night, "the small dataset should have a night val scene"
    rows = [ln for ln in summary.splitlines() if ln.startswith("| 1 |")]
    assert len(rows) == 1 and any(n in rows[0] for n in night) and "(night)" in rows[0]
    assert len(rec.rows("world/ego/occ/pred", "VoxelGridMap:voxel_indices")) == 1


BROKEN = [
    ('[view]\ncolour = "red"\n[select]\nscenes = "first"\n', "unknown key 'view.colour' in [view]"),
    ('speed = 3\n[select]\nscenes = "first"\n', "unknown key 'speed' in the top level"),
    ('[view]\nmask_mode = "sometimes"\n[select]\nscenes = "first"\n', "view.mask_mode = 'sometimes' is not one of"),
    ('[view]\nport = "80"\n[select]\nscenes = "first"\n', "view.port = '80' must be an integer"),
    ('[view]\nlayers = ["pred", "errrors"]\n[select]\nscenes = "first"\n', "unknown layer 'errrors'"),
    ('[select]\nscenes = "first"\nsamples = ["abc"]\n', "exactly one of scenes, samples, worst"),
    ('[select]\nworst = { split = "val", top = 0 }\n[view]\nbackend = "rerun"\n', "select.worst.top = 0 must be at least 1"),
    ('[select]\nworst = { split = "val", colour = 1 }\n[view]\nbackend = "rerun"\n', "unknown key 'select.worst.colour'"),
    ('[select]\nworst = { split = "val" }\n[model]\nenabled = false\n[view]\nbackend = "rerun"\n', "needs model.enabled = true"),
    ('[select]\nworst = { split = "val", by = "ray_iou" }\n[view]\nbackend = "rerun"\n', "must be miou, rayiou or class:<name>"),
    ('[select]\nscenes = ["a", "b"]\n', "the viser backend shows one scene"),
    ('[data]\nsource = "folder"\n[select]\nscenes = "first"\n', "needs data.dataroot"),
    ('[select\nscenes = "first"\n', "not valid TOML"),
    ('[select]\nsamples = ["a", "b"]\nframes = 2\n[view]\nbackend = "rerun"\n', "select.frames does not apply"),
    ('[select]\nscenes = "first"\n[model]\nprecision = "fp16"\n', "model.precision = 'fp16' is not one of fp32, bf16"),
    ('[select]\nscenes = "first"\n[model]\nprecision = "bf16"\npred = "p"\n', "with model.pred none runs"),
]


@pytest.mark.parametrize("text,message", BROKEN, ids=[m for _, m in BROKEN])
def test_a_broken_session_names_the_file_and_the_problem(text, message):
    with pytest.raises(SessionError) as e:
        parse_session(text, "sessions/broken.toml")
    assert str(e.value).startswith("sessions/broken.toml: ") and message in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_a_worst_session_by_a_class_records_the_frames_in_the_order_of_that_class_s_iou(small_dataset, tmp_path):
    import numpy as np

    from occmodel.classes import FREE, class_id

    road = class_id("driveable_surface")
    ds = NuScenes(small_dataset)
    tokens = [t for s in ds.split_scenes("val") for t in ds.sample_tokens(s)]
    folder = tmp_path / "pred"
    folder.mkdir()
    rng = np.random.default_rng(3)
    iou, occupied = {}, {}
    for tok, share in zip(tokens, rng.permutation(len(tokens)) / (len(tokens) + 1)):
        gt = ds.frame(tok).gt
        pred = gt.semantics.copy()
        cells = np.flatnonzero(pred == road)
        pred.flat[rng.choice(cells, int(share * len(cells)), replace=False)] = FREE  # a share of the road erased
        np.savez_compressed(folder / f"{tok}.npz", semantics=pred)
        seen = gt.mask_camera.astype(bool)  # Occ3D's region: mask_camera over the whole grid
        tp = int(((pred == road) & (gt.semantics == road) & seen).sum())
        iou[tok] = tp / int((((pred == road) | (gt.semantics == road)) & seen).sum())
        occupied[int((pred != FREE).sum())] = tok
    assert len(occupied) == len(tokens)  # each recorded frame is told apart by its voxel count
    text = f"""
[data]
source = "folder"
dataroot = "{small_dataset}"
[select]
worst = {{ split = "val", top = {len(tokens)}, by = "class:driveable_surface" }}
[model]
pred = "{folder}"
[view]
backend = "rerun"
layers = ["pred"]
[output]
dir = "{tmp_path / "rec"}"
"""
    (path,) = run_session(parse_session(text, "worst.toml"))
    rows = rank_rows(path, "world/ego/occ/pred", "VoxelGridMap:voxel_indices")
    assert [occupied[len(np.asarray(v).reshape(-1, 3))] for _, v in rows] == sorted(tokens, key=iou.get)  # worst first


def test_cli_reports_a_broken_session_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[view]\nbackend = "vizer"\n[select]\nscenes = "first"\n')
    for args, message in [([bad], "view.backend = 'vizer' is not one of rerun, viser"),
                          ([tmp_path / "missing.toml"], "session file not found"),
                          ([REVIEW, "--frames", 3], "select.frames applies to scenes"),
                          ([DEMO, "--top", 3], "--top applies to [select] worst")]:
        r = run_cli("occviz", "session", *args)
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    refused_choice(run_cli("occviz", "session", DEMO, "--precision", "fp8"), "--precision", "fp8", "fp32", "bf16")


def test_a_samples_session_records_those_frames_with_its_layers_and_mask(small_dataset, tmp_path):
    ds = NuScenes(small_dataset)
    tokens = [ds.sample_tokens(ds.scenes[1].token)[2], ds.sample_tokens(ds.scenes[0].token)[0]]
    text = f"""
name = "picked"
[data]
source = "folder"
dataroot = "{small_dataset}"
[select]
samples = {tokens!r}
[model]
enabled = false
[view]
backend = "rerun"
layers = ["gt"]
mask_mode = "camera-visible"
[output]
dir = "{tmp_path}"
""".replace("'", '"')
    paths = run_session(parse_session(text, "picked.toml"))
    assert paths == [tmp_path / "picked.rrd"]
    rows = rank_rows(paths[0], "world/ego/occ/gt", "VoxelGridMap:voxel_indices")
    assert [r for r, _ in rows] == [1, 2]  # in the order listed
    for (_, ijk), tok in zip(rows, tokens):
        scene, index = ds.resolve(tok)
        gt = ds.frame(tok, index=index).gt
        assert len(ijk) == int(((gt.semantics != 17) & gt.mask_camera).sum())
    assert "world/ego/occ/mask_lidar" not in Recording(paths[0]).paths  # not among the session's layers

"""The "why was it missed" layers in a recording: the stage layers split errors/fn exactly, each in its
own colour at the finest voxel size; level recall equals a brute-force count; the summary carries the
table; the benchmark switch turns it off; predictions without levels say why they are not traced."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from occmodel.classes import FREE
from occmodel.data.nuscenes import NuScenes
from occmodel.eval.metrics import evaluation_mask
from occviz.layers.attribution import attribution_enabled
from occviz.layers.names import fn_stage_names as fn_layer_names
from occviz.layers.frame import ERROR_COLORS
from test_attribution import brute_stages
from viewer_support import describe
from rrdutil import Recording
from viewer_support import torch_threads

FRAMES = 2
OCC = "world/ego/occ/"


@pytest.fixture(scope="module")
def recorded(small_dataset, tiny_predictor, tmp_path_factory):
    from occviz.pipeline.recordings import record_to_file

    ds = NuScenes(small_dataset)
    scene = ds.scenes[0]
    path = tmp_path_factory.mktemp("attrib") / "scene.rrd"
    with torch_threads(1):
        record_to_file(ds, scene.token, path, 0, FRAMES, tiny_predictor)
        frames = [ds.frame(tok, index=i) for i, tok in enumerate(ds.sample_tokens(scene.token)[:FRAMES])]
        preds = [tiny_predictor.predict(f) for f in frames]
    return Recording(path), frames, preds


def voxel_set(rows, t) -> set:
    return set(map(tuple, np.asarray(dict(rows)[t]).reshape(-1, 3).tolist()))


def test_stage_layers_hold_each_false_negative_where_a_brute_force_trace_loses_it(recorded, tiny_predictor):
    rec, frames, preds = recorded
    names = fn_layer_names(tiny_predictor.decoder_depth)
    assert [n.split("errors/fn/")[1] for n in names] == ["not_generated", *(f"pruned/{k}" for k in range(tiny_predictor.decoder_depth)), "head_free"]
    for t, (frame, pred) in enumerate(zip(frames, preds)):
        gt, mask = frame.gt.semantics, evaluation_mask(frame)
        fn = np.argwhere((gt != FREE) & (pred.labels == FREE) & mask)
        want = brute_stages(fn, pred.levels)
        assert voxel_set(rec.rows(OCC + "errors/fn", "VoxelGridMap:voxel_indices"), t) == set(map(tuple, fn.tolist()))
        got = {n.split("errors/fn/")[1]: voxel_set(rec.rows(OCC + n, "VoxelGridMap:voxel_indices"), t) for n in names}
        assert got == want
        assert sum(1 for v in want.values() if v) >= 2  # the tiny model loses voxels at more than one stage


def test_each_stage_has_its_own_colour_at_the_finest_size(recorded, tiny_predictor):
    rec, _, _ = recorded
    colours = {}
    for n in fn_layer_names(tiny_predictor.decoder_depth):
        path = OCC + n
        assert rec.frames(path, "VoxelGridMap:voxel_indices") == list(range(FRAMES))
        size = rec.rows(path, "VoxelGridMap:voxel_size")[0][1]
        assert np.allclose(size, 0.4)
        cols = {c for _, v in rec.rows(path, "VoxelGridMap:colors") for c in np.asarray(v).reshape(-1).tolist()}
        assert len(cols) <= 1  # one colour per layer (empty layers have none)
        colours[n] = cols
    # rerun packs colours as 0xRRGGBBAA
    known = {int.from_bytes(bytes([*map(int, c), 255]), "big") for c in ERROR_COLORS.values()}
    flat = [next(iter(c)) for c in colours.values() if c]
    assert len(flat) == len(set(flat)) and not set(flat) & known


def brute_recall(pred, gt, mask) -> list[float]:
    out = []
    gt_ijk = np.argwhere((gt != FREE) & mask)
    for lv in pred.levels:
        s = np.asarray(lv.stride)
        cells = {tuple(c) for c in (gt_ijk // s * s).tolist()}
        kept = {tuple(c) for c, k in zip(lv.coords.tolist(), lv.kept) if k}
        out.append(len(cells & kept) / len(cells))
    return out


def test_level_recall_scalars_equal_a_brute_force_count(recorded):
    rec, frames, preds = recorded
    for t, (frame, pred) in enumerate(zip(frames, preds)):
        want = brute_recall(pred, frame.gt.semantics, evaluation_mask(frame))
        for k, r in enumerate(want):
            got = dict(rec.rows(f"metrics/levels/{k}/recall", "Scalars:scalars"))[t][0]
            assert got == pytest.approx(r, abs=1e-6)


def test_summary_document_holds_the_scene_table(recorded):
    rec, frames, preds = recorded
    text = rec.rows("summary", "TextDocument:text")[0][1][0]
    missed = 0
    for frame, pred in zip(frames, preds):
        gt, mask = frame.gt.semantics, evaluation_mask(frame)
        missed += int(((gt != FREE) & mask & (pred.labels != gt)).sum())  # FN and wrong class together
    assert "## Where the missed voxels were lost" in text
    assert f"| **all** | **{missed}** |" in text
    assert re.search(r"\| pruned at level 0 \(stride \d+x\d+x\d+\) \| \d+ \|", text)


def test_the_switch_turns_attribution_off_and_on(small_dataset, tiny_predictor):
    ds = NuScenes(small_dataset)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[0])
    with torch_threads(1), attribution_enabled(False):
        off, m_off = describe(frame, tiny_predictor)
    with torch_threads(1):
        on, m_on = describe(frame, tiny_predictor)
    assert not any(k.startswith("errors/fn/") for k in off.voxels) and "attribution" not in m_off
    assert not any(k.startswith("metrics/levels/") for k in off.scalars)
    assert {k for k in on.voxels if k.startswith("errors/fn/")} == set(fn_layer_names(tiny_predictor.decoder_depth))
    assert m_on["attribution"].frames == 1
    assert set(off.voxels) | set(on.voxels) == set(on.voxels)  # everything else is still there


class LevellessPredictor:
    """A prediction as read from a directory: labels, no decoder levels."""

    def __init__(self, predictor):
        self.predictor, self.decoder_depth = predictor, predictor.decoder_depth

    def predict(self, frame):
        return dataclasses.replace(self.predictor.predict(frame), levels=[])


def test_predictions_without_levels_say_why_they_are_not_traced(small_dataset, tiny_predictor):
    from occviz.layers.summary import scene_summary

    ds = NuScenes(small_dataset)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[0])
    with torch_threads(1):
        layers, m = describe(frame, LevellessPredictor(tiny_predictor))
    assert "errors/fn" in layers.voxels and not any(k.startswith("errors/fn/") for k in layers.voxels)
    text = scene_summary("s", [(0, frame.sample_token, m)])
    assert "Not traced in 1 frame:" in text and "loaded from a directory have no levels" in text


def test_sessions_accept_the_stage_layers_and_refuse_unknown_stages():
    from occviz.sessions import SessionError, parse_session

    s = parse_session('[view]\nlayers = ["pred", "errors/fn/pruned/1", "errors/fn/head_free"]\n[select]\nscenes = "first"\n', "s.toml")
    assert "errors/fn/pruned/1" in s.layers
    with pytest.raises(SessionError, match="unknown layer 'errors/fn/pruned'"):
        parse_session('[view]\nlayers = ["errors/fn/pruned"]\n[select]\nscenes = "first"\n', "s.toml")


@pytest.mark.slow
def test_bench_measures_the_export_with_attribution_off_and_on(small_dataset, tiny_predictor):
    from occviz.bench.scene import bench_attribution_cost, format_attribution_cost

    ds = NuScenes(small_dataset)
    with torch_threads(1):
        cost = bench_attribution_cost(ds, ds.scenes[0].token, tiny_predictor, frames=1, rounds=1)
    # the "on" recording carries the stage layers and level scalars, the "off" one does not
    assert cost["on"]["bytes_per_frame"] > cost["off"]["bytes_per_frame"]
    assert cost["attribution_s"] > 0 and cost["overhead"] == pytest.approx(cost["on"]["wall_s"] / cost["off"]["wall_s"] - 1)
    assert "overhead of attribution" in format_attribution_cost(cost)

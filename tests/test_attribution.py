"""Where each missed voxel was lost (occmodel.eval.attribution), on hand-built decoder levels whose answer
is known voxel by voxel, and on a real Predictor run checked against the labels and a brute-force trace."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occmodel.eval.attribution import (HEAD_FREE, NO_LEVEL, NOT_GENERATED, PRUNED, WRONG_CLASS, AttributionUnavailable,
                                  attribute, stage_names)
from occmodel.eval.attribution_summary import AttributionSummary
from occmodel.classes import FREE
from occmodel.geometry import GRID_SHAPE
from occmodel.model.predictor import LevelRecord

O = np.array([100, 100, 0])  # the ego origin's column: voxels near it lie in the 0-20 m band
STRIDES = [(4, 4, 4), (2, 2, 2), (1, 1, 1)]

# name: (finest index, GT class, predicted class, stage, level); indices relative to O unless absolute
CASES = {
    "A never generated": ((40, 40, 0), 11, FREE, NOT_GENERATED, 0),
    "B pruned at the coarsest level": ((9, 1, 1), 4, FREE, PRUNED, 0),
    "C pruned at the finest level": ((1, 0, 0), 7, FREE, PRUNED, 2),
    "D dropped by the head": ((0, 0, 0), 14, FREE, HEAD_FREE, NO_LEVEL),
    "E wrong class": ((16, 0, 0), 4, 1, WRONG_CLASS, NO_LEVEL),
    "H pruned at the middle level": ((3, 1, 1), 15, FREE, PRUNED, 1),
    # pruned at level 0; a skip connection re-creates its level-1 and level-2 cells: the first loss counts
    "S pruned, then re-created by a skip": ((10, 0, 0), 16, FREE, PRUNED, 0),
    "I parent kept but cell missing at level 1": ((20, 0, 0), 1, FREE, NOT_GENERATED, 1),
}
FOUND = {"F": ((17, 0, 0), 4), "K": ((0, 1, 0), 11)}  # predicted right: not missed
J_ABS = (0, 0, 0)  # a grid corner, 56 m out, never generated


def hand_built():
    """Labels, GT, mask and three decoder levels (coords relative to O, rows shuffled)."""
    gt = np.full(GRID_SHAPE, FREE, np.uint8)
    pred = np.full(GRID_SHAPE, FREE, np.uint8)
    mask = np.zeros(GRID_SHAPE, bool)
    for ijk, g, p, _, _ in CASES.values():
        i = tuple(O + ijk)
        gt[i], pred[i], mask[i] = g, p, True
    for ijk, g in FOUND.values():
        i = tuple(O + ijk)
        gt[i], pred[i], mask[i] = g, g, True
    gt[J_ABS], mask[J_ABS] = 13, True
    gt[150, 150, 5] = 15  # occupied and never generated, but outside the evaluation mask: not counted
    pred[160, 160, 3] = 4  # a false positive: not a miss
    gen = {  # level -> [(corner relative to O, logit)]
        0: [((0, 0, 0), 2.0), ((8, 0, 0), -1.0), ((16, 0, 0), 1.0), ((20, 0, 0), 0.5), ((60, 60, 0), -3.0)],
        1: [((0, 0, 0), 1.0), ((2, 0, 0), 0.0), ((16, 0, 0), 1.0), ((10, 0, 0), 1.0), ((0, 2, 0), -1.0), ((18, 0, 0), -2.0)],
        2: [((0, 0, 0), 1.0), ((1, 0, 0), -0.5), ((0, 1, 0), 1.0), ((16, 0, 0), 1.0), ((17, 0, 0), 1.0), ((10, 0, 0), 3.0),
            ((1, 1, 0), -1.0)],
    }
    rng = np.random.default_rng(0)
    levels = []
    for k, stride in enumerate(STRIDES):
        coords = np.array([c for c, _ in gen[k]], np.int64) + O
        logits = np.array([v for _, v in gen[k]], np.float32)
        order = rng.permutation(len(coords))
        levels.append(LevelRecord(stride, coords[order], logits[order], logits[order] > 0))
    return pred, gt, mask, levels


def test_each_hand_built_voxel_is_lost_where_it_was_built_to_be_lost():
    pred, gt, mask, levels = hand_built()
    att = attribute(pred, levels, gt, mask)
    got = {tuple(ijk): (int(s), int(k)) for ijk, s, k in zip(att.ijk.tolist(), att.stage, att.level)}
    want = {tuple(int(v) for v in O + ijk): (stage, level) for ijk, _, _, stage, level in CASES.values()}
    want[J_ABS] = (NOT_GENERATED, 0)
    assert got == want  # also: F, K (found), the FP and the voxel outside the mask are not listed
    i = {tuple(v): n for n, v in enumerate(att.ijk.tolist())}
    e = i[tuple(int(v) for v in O + CASES["E wrong class"][0])]
    assert (att.gt_class[e], att.pred_class[e]) == (4, 1)


def test_per_level_recall_counts_gt_cells_at_each_stride():
    pred, gt, mask, levels = hand_built()
    att = attribute(pred, levels, gt, mask)
    # worked by hand: level 0 has 6 GT cells at stride 4, 3 kept; level 1 8 at stride 2, 3 kept; level 2 11, 5 kept
    assert att.gt_cells.tolist() == [6, 8, 11]
    assert att.gt_cells_kept.tolist() == [3, 3, 5]
    assert att.recall == pytest.approx([3 / 6, 3 / 8, 5 / 11])


def test_summary_counts_shares_classes_and_bands():
    pred, gt, mask, levels = hand_built()
    s = AttributionSummary.of(attribute(pred, levels, gt, mask))
    assert s.counts == {"not_generated": 3, "pruned/0": 2, "pruned/1": 1, "pruned/2": 1, "head_free": 1, "wrong_class": 1}
    assert (s.missed, s.false_negatives) == (9, 8)
    d = json.loads(json.dumps(s.to_dict()))  # JSON-ready as it is
    assert d["shares"]["pruned/0"] == pytest.approx(2 / 9)
    assert d["by_class"]["car"] == {"not_generated": 0, "pruned/0": 1, "pruned/1": 0, "pruned/2": 0, "head_free": 0, "wrong_class": 1}
    # A is 23 m out, J (a grid corner) 56 m, the rest within 9 m of the ego
    assert d["by_band"]["20-40m"]["not_generated"] == 1 and d["by_band"]["40m+"]["not_generated"] == 1
    assert sum(d["by_band"]["0-20m"].values()) == 7
    md = s.markdown()
    assert "| pruned at level 0 (stride 4x4x4) | 2 | 22.2 % |" in md
    assert "| never generated (no parent site) | 3 | 33.3 % | 1 (14 %) | 1 (100 %) | 1 (100 %) |" in md
    assert "| 1 | 2x2x2 | 8 | 3 | 37.5 % |" in md
    both = s + s
    assert both.counts["pruned/0"] == 4 and both.frames == 2 and both.level_recall == pytest.approx(s.level_recall)


def test_stage_selection_and_names():
    pred, gt, mask, levels = hand_built()
    att = attribute(pred, levels, gt, mask)
    assert stage_names(3) == ["not_generated", "pruned/0", "pruned/1", "pruned/2", "head_free", "wrong_class"]
    assert att.select("pruned/2").sum() == 1
    assert tuple(att.ijk[att.select("pruned/2")][0]) == tuple(O + CASES["C pruned at the finest level"][0])
    with pytest.raises(ValueError, match="unknown stage"):
        att.select("pruned/3")


def test_predictions_without_levels_are_refused_with_a_reason():
    pred, gt, mask, _ = hand_built()
    for levels in (None, []):
        with pytest.raises(AttributionUnavailable, match="loaded from a directory have no levels"):
            attribute(pred, levels, gt, mask)


def test_an_empty_input_loses_everything_at_the_coarsest_level():
    pred, gt, mask, _ = hand_built()
    empty = [LevelRecord(s, np.zeros((0, 3), np.int64), np.zeros(0, np.float32), np.zeros(0, bool)) for s in STRIDES]
    att = attribute(np.full(GRID_SHAPE, FREE, np.uint8), empty, gt, mask)
    assert len(att.ijk) == int(((gt != FREE) & mask).sum())
    assert (att.stage == NOT_GENERATED).all() and (att.level == 0).all()
    assert att.gt_cells_kept.tolist() == [0, 0, 0]


def brute_stages(fn_ijk: np.ndarray, levels) -> dict[str, set]:
    """Where each false negative was lost, by the definition in numpy over the level coordinates: at the first
    decoder level whose cell (the voxel's coordinates floored to that level's stride) was never generated, or
    generated and pruned; a voxel whose cells were kept at every level was lost by the head (predicted free)."""
    def keys(c: np.ndarray) -> np.ndarray:
        c = np.asarray(c, np.int64).reshape(-1, 3)
        return (c[:, 0] * 1024 + c[:, 1]) * 1024 + c[:, 2]

    out: dict[str, set] = {"not_generated": set()}
    left = np.asarray(fn_ijk, np.int64)
    for k, lv in enumerate(levels):
        stride = np.asarray(lv.stride, np.int64)
        cell = keys(left // stride * stride)
        generated = np.isin(cell, keys(lv.coords))
        kept = np.isin(cell, keys(np.asarray(lv.coords)[np.asarray(lv.kept, bool)]))
        out["not_generated"] |= set(map(tuple, left[~generated].tolist()))
        out[f"pruned/{k}"] = set(map(tuple, left[generated & ~kept].tolist()))
        left = left[kept]
    out["head_free"] = set(map(tuple, left.tolist()))
    return out


def test_real_predictor_stage_counts_sum_to_the_false_negatives(small_dataset):
    import torch

    from occmodel.data.nuscenes import NuScenes
    from occmodel.eval.metrics import evaluation_mask
    from occmodel.model.predictor import Predictor

    ds = NuScenes(small_dataset)
    tok = ds.sample_tokens(ds.scenes[0].token)[1]
    frame = ds.frame(tok)
    predictor = Predictor()  # the bundled checkpoint
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        pred = predictor.predict(frame)
    finally:
        torch.set_num_threads(old)
    gt, mask = frame.gt.semantics, evaluation_mask(frame)
    att = attribute(pred.labels, pred.levels, gt, mask)
    fn = (gt != FREE) & (pred.labels == FREE) & mask
    wrong = (gt != FREE) & (pred.labels != FREE) & (pred.labels != gt) & mask
    s = AttributionSummary.of(att)
    assert fn.sum() > 0
    assert s.false_negatives == int(fn.sum()) and s.counts["wrong_class"] == int(wrong.sum())
    assert sum(s.counts.values()) == int(fn.sum() + wrong.sum())
    # every FN voxel is lost where the definition, applied over the level coordinates, loses it
    want = brute_stages(np.argwhere(fn), pred.levels)
    assert {name: set(map(tuple, att.ijk[att.select(name)].tolist())) for name in want} == want
    assert len(att.strides) == predictor.decoder_depth and att.strides[-1] == (1, 1, 1)
    assert ((att.recall >= 0) & (att.recall <= 1)).all()


def test_a_summary_takes_the_strides_of_its_first_traced_frame_and_counts_untraced_ones():
    pred, gt, mask, levels = hand_built()

    with pytest.raises(AttributionUnavailable):  # a prediction as read from files: labels only
        attribute(pred, None, gt, mask)
    s = AttributionSummary()
    s.frames_without_levels = 1  # as the frame pipeline counts such a frame
    s = s + AttributionSummary.of(attribute(pred, levels, gt, mask))
    assert s.strides == STRIDES and s.counts["pruned/2"] == 1 and (s.frames, s.frames_without_levels) == (1, 1)
    d = s.to_dict()
    assert d["frames_without_levels"] == 1 and "loaded from a directory" in d["note"]
    untraced = AttributionSummary()
    untraced.frames_without_levels = 2
    both = untraced + s
    assert both.counts == s.counts and (both.frames, both.frames_without_levels) == (1, 3)
    assert "No frame traced" not in both.markdown() and "Not traced in 3 frames" in both.markdown()
    with pytest.raises(ValueError, match="do not add up"):
        s + AttributionSummary.of(attribute(pred, levels[1:], gt, mask))

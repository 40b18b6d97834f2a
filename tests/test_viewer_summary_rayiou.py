"""The scene summary's RayIoU: the frames' ray counts summed over the scene, then IoU (SparseOcc's
definition), for one model and for a comparison of two."""

from __future__ import annotations

import numpy as np

from occmodel.classes import NUM_SEMANTIC
from occmodel.eval.metrics import metrics_from_confusion
from occviz.layers.summary import scene_summary


class Src:
    def __init__(self, name):
        self.name, self.description, self.decoder_depth = name, f"the {name} model", 0


def frame_counts(rng, absent=()):
    gt = rng.integers(0, 200, NUM_SEMANTIC)
    pred = rng.integers(0, 200, NUM_SEMANTIC)
    for c in absent:
        gt[c] = pred[c] = 0
    tp1 = np.minimum(rng.integers(0, 150, NUM_SEMANTIC), np.minimum(gt, pred))
    tp2 = np.minimum(tp1 + rng.integers(0, 30, NUM_SEMANTIC), np.minimum(gt, pred))
    tp4 = np.minimum(tp2 + rng.integers(0, 30, NUM_SEMANTIC), np.minimum(gt, pred))
    return gt, pred, np.stack([tp1, tp2, tp4]), int(gt.sum())


def per_frame(rng, n, absent=()):
    conf = np.zeros((18, 18), np.int64)
    np.fill_diagonal(conf, 5)
    return [(i, f"tok{i}", {**metrics_from_confusion(conf), "ray_counts": frame_counts(rng, absent)}) for i in range(n)]


def oracle(frames) -> dict:
    """RayIoU written out here: sums, IoU per class and threshold, mean over classes seen, then thresholds."""
    gt = sum(np.asarray(f[2]["ray_counts"][0], float) for f in frames)
    pred = sum(np.asarray(f[2]["ray_counts"][1], float) for f in frames)
    tp = sum(np.asarray(f[2]["ray_counts"][2], float) for f in frames)
    at = {}
    for j, t in enumerate(("1", "2", "4")):
        seen = (gt + pred) > 0
        at[t] = float(np.mean(tp[j][seen] / (gt + pred - tp[j])[seen]))
    return {"mean": float(np.mean(list(at.values()))), **at}


def rows(text: str) -> dict[str, list[str]]:
    out = {}
    for ln in text.splitlines():
        if not ln.startswith("|"):
            continue
        cells = [c.strip() for c in ln.strip("|").split("|")]
        if cells and cells[0].startswith("RayIoU"):
            out[cells[0]] = cells[1:]
    return out


def test_one_model_rayiou_from_summed_counts():
    frames = per_frame(np.random.default_rng(0), 4, absent=(3, 9))
    want = oracle(frames)
    got = rows(scene_summary("s", frames, sources=[Src("a")]))
    assert got == {"RayIoU": [f"{100 * want['mean']:.1f}"], **{f"RayIoU@{t}": [f"{100 * want[t]:.1f}"] for t in "124"}}
    # summed counts, not a mean of the frames' own values (they differ on these counts)
    per = np.mean([oracle([f])["mean"] for f in frames])
    assert f"{100 * per:.1f}" != got["RayIoU"][0]


def test_two_models_a_b_and_difference():
    rng = np.random.default_rng(1)
    a, b = per_frame(rng, 3), per_frame(rng, 3, absent=(0,))
    wa, wb = oracle(a), oracle(b)
    got = rows(scene_summary("s", a, sources=[Src("a"), Src("b")], per_model=[a, b]))
    for label, k in (("RayIoU", "mean"), ("RayIoU@1", "1"), ("RayIoU@2", "2"), ("RayIoU@4", "4")):
        assert got[label] == [f"{100 * wa[k]:.1f}", f"{100 * wb[k]:.1f}", f"{100 * (wb[k] - wa[k]):+.1f}"], label


def test_no_ray_counts_no_rayiou_table():
    frames = per_frame(np.random.default_rng(2), 2)
    for _, _, m in frames:
        del m["ray_counts"]
    assert rows(scene_summary("s", frames, sources=[Src("a")])) == {}

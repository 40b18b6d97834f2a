"""The bundled checkpoint: packaged, small, loadable by default, and it scores what the README says."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from occmodel.model import checkpoint as ckpt
from occmodel.data import synth  # the project's own module: a broken import must fail, never skip
from occmodel.eval.metrics import OccMetrics, evaluation_mask, frame_metrics, native_region
from occmodel.model.predictor import Predictor
from conftest import refused_choice

README = Path(__file__).resolve().parents[1] / "README.md"
FREE = 17  # Occ3D's free label (README, "Conventions")


def test_bundled_files_are_small_and_describe_their_training():
    w, c = ckpt.paths(ckpt.BUNDLED)
    assert w.is_file() and c.is_file()
    assert w.stat().st_size <= 20 * 1000 * 1000
    meta = ckpt.read_config(w)
    assert meta["training"]["command"].startswith("occmodel train")
    assert meta["training"]["data"]["frames"] > 0
    assert len(meta["class_weights"]) == 18


def test_default_predictor_loads_the_bundled_weights():
    p = Predictor()
    assert p.decoder_depth == 3
    assert p.meta["model"] == ckpt.read_config(ckpt.BUNDLED)["model"]


def published() -> tuple[float, float]:
    """The README's val figures: completion IoU and mIoU, in %."""
    m = re.search(r"completion IoU ([\d.]+) %, mIoU ([\d.]+) %", README.read_text(encoding="utf-8"))
    assert m, "the README no longer states the bundled model's val IoU / mIoU"
    return float(m.group(1)), float(m.group(2))


class ByHand:
    """IoU and mIoU counted voxel by voxel with numpy, independently of occmodel.eval.metrics:
    completion IoU = |pred occupied & gt occupied| / |pred occupied | gt occupied| inside the mask,
    class IoU = |pred c & gt c| / |pred c | gt c| summed over frames, mIoU = mean over classes seen."""

    def __init__(self):
        self.inter = self.union = 0
        self.c_inter = np.zeros(17, np.int64)
        self.c_union = np.zeros(17, np.int64)

    def add(self, pred, gt, mask):
        p, g = pred[mask], gt[mask]
        po, go = p != FREE, g != FREE
        self.inter += int((po & go).sum())
        self.union += int((po | go).sum())
        for c in range(17):
            self.c_inter[c] += int(((p == c) & (g == c)).sum())
            self.c_union[c] += int(((p == c) | (g == c)).sum())

    def iou(self):
        return self.inter / self.union

    def miou(self):
        seen = self.c_union > 0
        return float(np.mean(self.c_inter[seen] / self.c_union[seen]))


@pytest.mark.slow
def test_bundled_model_scores_the_readme_figures_on_val():
    from occmodel.data.cache import embedded_dataroot
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(embedded_dataroot(progress=False))
    p = Predictor()
    hand, acc = ByHand(), OccMetrics()
    for tok in [t for s in ds.split_scenes("val") for t in ds.sample_tokens(s)]:
        frame = ds.frame(tok)
        if frame.gt is None:
            continue
        pred = p.predict(frame).labels
        mask = evaluation_mask(frame, native_region(p.cameras))  # the region the README's figure is for
        hand.add(pred, frame.gt.semantics, mask)
        acc.update(pred, frame.gt.semantics, mask)
    iou, miou = published()
    # the published figures are rounded to 0.1 %; allow a little more for float order across thread counts
    assert abs(100 * hand.iou() - iou) <= 0.3, f"completion IoU {100 * hand.iou():.2f} %, README says {iou} %"
    assert abs(100 * hand.miou() - miou) <= 0.3, f"mIoU {100 * hand.miou():.2f} %, README says {miou} %"
    res = acc.compute()  # what `occmodel eval` prints agrees with the count by hand
    assert res["iou"] == pytest.approx(hand.iou(), abs=1e-12) and res["miou"] == pytest.approx(hand.miou(), abs=1e-12)


@pytest.fixture(scope="module")
def unseen_scene(tmp_path_factory):
    from occmodel.data.nuscenes import NuScenes

    root = synth.generate(tmp_path_factory.mktemp("unseen") / "d", scenes=1, frames=2, seed=97, progress=False)
    ds = NuScenes(root)
    return [ds.frame(t) for s in ds.split_scenes("train") + ds.split_scenes("val") for t in ds.sample_tokens(s)]


def test_bundled_model_completes_an_unseen_scene(unseen_scene):
    # a scene from a seed the training never saw; scored by hand and by occmodel.eval.metrics alike
    p = Predictor()
    hand = ByHand()
    for frame in unseen_scene:
        pred = p.predict(frame)
        mask = evaluation_mask(frame, native_region(p.cameras))  # the region the README's figure is for
        one = ByHand()
        one.add(pred.labels, frame.gt.semantics, mask)
        hand.add(pred.labels, frame.gt.semantics, mask)
        assert frame_metrics(pred.labels, frame.gt.semantics, mask)["iou"] == pytest.approx(one.iou(), abs=1e-12)
    # within 10 points of the README's val figure: a different seed, the same kind of scene
    assert 100 * hand.iou() >= published()[0] - 10, f"completion IoU {100 * hand.iou():.1f} % on an unseen scene"


def test_bf16_predicts_what_fp32_predicts_and_scores_the_same(unseen_scene):
    # --precision bf16 (weights and features in bfloat16, GEMMs accumulating in float32) against the
    # float32 model: the same occupied voxels and labels but for a few near-ties, and the same score
    p32, p16 = Predictor(), Predictor(precision="bf16")
    assert p16.net.completion.stem[0].weight.dtype == torch.bfloat16
    h32, h16 = ByHand(), ByHand()
    for frame in unseen_scene:
        a, b = p32.predict(frame), p16.predict(frame)
        occ_a, occ_b = a.labels != FREE, b.labels != FREE
        assert (occ_a & occ_b).sum() / (occ_a | occ_b).sum() >= 0.97
        both = occ_a & occ_b
        assert (a.labels[both] == b.labels[both]).mean() >= 0.95
        assert [lv.logits.dtype for lv in b.levels] == [np.float32] * len(b.levels)  # records stay float32
        mask = evaluation_mask(frame, native_region(p32.cameras))
        h32.add(a.labels, frame.gt.semantics, mask)
        h16.add(b.labels, frame.gt.semantics, mask)
    assert abs(h32.iou() - h16.iou()) <= 0.01 and abs(h32.miou() - h16.miou()) <= 0.02


def test_an_unknown_precision_is_one_line_before_any_data_is_prepared(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from occmodel.cli import app

    monkeypatch.setenv("OCCVIZ_DATA_DIR", str(tmp_path / "data"))  # an empty cache: nothing may be generated
    for cmd in (["eval"], ["predict", "--out", str(tmp_path / "p")]):
        r = CliRunner().invoke(app, [*cmd, "--precision", "fp16", "--limit", "1"])
        refused_choice(r, "--precision", "fp16", "fp32", "bf16")
    assert not (tmp_path / "data").exists() and not (tmp_path / "p").exists()

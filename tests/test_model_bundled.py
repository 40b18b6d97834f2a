"""The bundled checkpoint: packaged, small, loadable by default, and it has actually learned the task."""

from __future__ import annotations

import numpy as np
import pytest

from occmodel import checkpoint as ckpt
from occmodel.metrics import evaluation_mask, frame_metrics
from occmodel.predictor import Predictor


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


@pytest.fixture(scope="module")
def unseen_scene(tmp_path_factory):
    synth = pytest.importorskip("occmodel.data.synth")
    from occmodel.data.nuscenes import NuScenes

    root = synth.generate(tmp_path_factory.mktemp("unseen") / "d", scenes=1, frames=2, seed=97, progress=False)
    ds = NuScenes(root)
    return [ds.frame(t) for s in ds.split_scenes("train") + ds.split_scenes("val") for t in ds.sample_tokens(s)]


def test_bundled_model_completes_an_unseen_scene(unseen_scene):
    # a scene from a seed the training never saw: a learned model completes well above chance
    p = Predictor()
    ious = []
    for frame in unseen_scene:
        pred = p.predict(frame)
        m = frame_metrics(pred.labels, frame.gt.semantics, evaluation_mask(frame))
        ious.append(m["iou"])
        assert pred.timings["total"] < 5.0
    assert np.mean(ious) > 0.5

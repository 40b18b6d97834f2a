"""What a session's layers and mask mode do to a recording (FilteredSink), and the filter columns of
the Viser app's per-frame cache, checked against the Occ3D masks of a real synthetic frame."""

from __future__ import annotations

import numpy as np
import pytest

from occmodel.classes import CLASS_NAMES, FREE
from occmodel.data.nuscenes import NuScenes
from viewer_support import describe
from occviz.sinks.filtered import FilteredSink, layer_predicate
from occviz.sinks.viser.frames import build_view_frame, select


class Capture:
    def __init__(self):
        self.frames, self.summaries = [], []

    def log_frame(self, layers, rank=None):
        self.frames.append((layers, rank))

    def log_summary(self, md):
        self.summaries.append(md)


@pytest.fixture(scope="module")
def frame(small_dataset):
    ds = NuScenes(small_dataset)
    return ds, ds.frame(ds.sample_tokens(ds.scenes[0].token)[0], index=0)


def test_layer_groups_select_layers():
    keep = layer_predicate(["gt", "errors", "levels"])
    assert keep("gt") and keep("errors/fp") and keep("levels/1/pruned")
    assert not keep("pred") and not keep("mask_camera") and not keep("input")
    assert layer_predicate(["all"]) is None and layer_predicate(None) is None


@pytest.mark.parametrize("mode,mask_name", [("camera-visible", "mask_camera"), ("LiDAR-visible", "mask_lidar")])
def test_mask_mode_cuts_gt_to_the_mask_and_leaves_other_layers(frame, mode, mask_name):
    ds, f = frame
    layers, _ = describe(f)
    cap = Capture()
    sink = FilteredSink(cap, layer_predicate(["gt", "mask_camera"]), mode, load_gt=lambda L: ds.occ.load(L.scene_name, L.sample_token))
    sink.log_frame(layers, rank=3)
    sink.log_summary("# s")
    out, rank = cap.frames[0]
    mask = getattr(f.gt, mask_name)
    assert rank == 3 and cap.summaries == ["# s"]
    assert set(out.voxels) == {"gt", "mask_camera"}  # mask_lidar dropped by the layer selection
    assert len(out.voxels["gt"]) == int(((f.gt.semantics != FREE) & mask).sum()) > 0
    assert len(out.voxels["mask_camera"]) == len(layers.voxels["mask_camera"])  # a mask layer is not cut again
    assert out.image is layers.image and len(out.lidar_3d.positions) == len(layers.lidar_3d.positions)
    assert len(layers.voxels["gt"]) == int((f.gt.semantics != FREE).sum())  # the caller's layers are untouched


def test_view_frame_filters_match_the_masks_and_classes(frame):
    _, f = frame
    vf = build_view_frame(describe(f)[0], f.gt)
    sem = f.gt.semantics
    assert vf.layers.image.shape[1] == 640  # the frustum image is kept small
    for mode, mask in (("camera-visible", f.gt.mask_camera), ("LiDAR-visible", f.gt.mask_lidar)):
        assert len(select(vf, "gt", mode)) == int(((sem != FREE) & mask).sum())
    for c in np.unique(sem[sem != FREE])[:3]:
        got = select(vf, "gt", "camera-visible", CLASS_NAMES[c])
        assert len(got) == int(((sem == c) & f.gt.mask_camera).sum())
        assert (got.labels == c).all()
    with pytest.raises(ValueError, match="unknown mask mode"):
        select(vf, "gt", "sometimes")

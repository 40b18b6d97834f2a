"""Flow shown: arrows on the occupied voxels that move, one per 2x2 column block, counted here from a
hand-built volume; the flow error on the true positives; the layers reach Rerun, Viser and the render's
BEV flow panel, and a session's layer list switches them like every other layer."""

from __future__ import annotations

import numpy as np
import pytest

from occmodel.data.frame import Frame, OccupancyGT

FREE = 17


def volume():
    """A moving car (x 100..103, y 50..52, z 2..4, flow (3, 4) m/s), a slow one (0.05 m/s), a static wall,
    and a free voxel carrying flow (none of those three moves as far as arrows go)."""
    sem = np.full((200, 200, 16), FREE, np.uint8)
    flow = np.zeros((200, 200, 16, 2), np.float32)
    sem[100:104, 50:53, 2:5] = 4
    flow[100:104, 50:53, 2:5] = (3.0, 4.0)
    sem[60:62, 60:62, 2] = 4
    flow[60:62, 60:62, 2] = (0.05, 0.0)
    sem[10:20, 150, 0:6] = 15
    flow[30, 30, 3] = (5.0, 0.0)  # free: no object there, whatever the array says
    return sem, flow


def hand_count(sem, flow):
    """Blocks of 2x2 columns holding an occupied voxel faster than 0.1 m/s, and each block's voxel the
    arrow starts at (the highest, then the lowest x, then y), by a plain loop."""
    blocks = {}
    for i, j, k in zip(*np.nonzero(sem != FREE)):
        if np.hypot(*flow[i, j, k]) > 0.1:
            b = (i // 2, j // 2)
            cand = (-k, i, j)
            if b not in blocks or cand < blocks[b]:
                blocks[b] = cand
    return {b: (i, j, -mk) for b, (mk, i, j) in blocks.items()}


def test_arrows_only_on_moving_occupied_voxels_one_per_block():
    from occviz.layers.flow import flow_arrows

    sem, flow = volume()
    arrows = flow_arrows(sem != FREE, flow)
    want = hand_count(sem, flow)
    assert len(want) == 4 and len(arrows) == len(want)  # x 100..103 -> 2 blocks, y 50..52 -> 2 blocks
    starts = {tuple(np.floor((o - (-40.0, -40.0, -1.0)) / 0.4).astype(int)) for o in arrows.origins}
    assert starts == set(want.values())  # the highest voxel (z 4) of each block, its lowest x, y
    np.testing.assert_allclose(arrows.vectors, [[0.75, 1.0, 0.0]] * 4, atol=1e-6)  # 0.25 s at (3, 4) m/s


def test_arrows_are_coloured_by_speed():
    from occviz.layers.flow import flow_arrows

    sem = np.full((200, 200, 16), FREE, np.uint8)
    flow = np.zeros((200, 200, 16, 2), np.float32)
    sem[10, 10, 2] = sem[20, 20, 2] = sem[30, 30, 2] = 4
    flow[10, 10, 2], flow[20, 20, 2], flow[30, 30, 2] = (1.0, 0.0), (0.0, -1.0), (12.0, 0.0)
    a = flow_arrows(sem != FREE, flow)
    by_x = {round(float(o[0]), 1): tuple(c) for o, c in zip(a.origins, a.colors)}
    slow, slow_too, fast = by_x[-35.8], by_x[-31.8], by_x[-27.8]
    assert slow == slow_too != fast  # the speed decides, not the direction


def test_flow_error_is_the_true_positives_by_error_magnitude():
    from occviz.layers.flow import flow_error

    tp = np.zeros((200, 200, 16), bool)
    tp[5, 5, 5] = tp[6, 6, 6] = tp[7, 7, 7] = True
    gt = np.zeros((200, 200, 16, 2), np.float32)
    pred = gt.copy()
    pred[6, 6, 6] = (0.3, 0.4)  # error 0.5
    pred[7, 7, 7] = (0.0, 0.5)  # error 0.5 the other way
    pred[9, 9, 9] = (9.0, 9.0)  # not a true positive: not drawn
    v = flow_error(tp, pred, gt)
    assert {tuple(i) for i in v.indices} == {(5, 5, 5), (6, 6, 6), (7, 7, 7)}
    col = {tuple(i): tuple(c) for i, c in zip(v.indices, v.colors)}
    assert col[(6, 6, 6)] == col[(7, 7, 7)] != col[(5, 5, 5)]


def flow_frame():
    sem, flow = volume()
    gt = OccupancyGT(sem, np.ones_like(sem, bool), np.ones_like(sem, bool), flow)
    K = np.array([[800.0, 0, 400], [0, 800, 225], [0, 0, 1]])
    cam = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]], float)
    return Frame(sample_token="t", scene_token="s", scene_name="scene-x", index=0, timestamp=0, lidar_to_ego=np.eye(4),
                 ego_to_global_lidar=np.eye(4), points=np.zeros((1, 5), np.float32), gt=gt,
                 image=np.zeros((450, 800, 3), np.uint8), intrinsics=K, cam_to_ego=cam, ego_to_global_cam=np.eye(4))


def test_the_flow_layers_reach_rerun_and_a_session_switches_them(tmp_path):
    from rrdutil import Recording

    from occviz.layers.frame import sensor_layers
    from occviz.layers.names import layer_predicate
    from occviz.sinks.filtered import FilteredSink
    from occviz.sinks.rerun.sink import RerunSink, open_recording

    layers = sensor_layers(flow_frame())
    paths = {}
    for name, keep in (("all", None), ("no_flow", layer_predicate(["gt", "camera"]))):
        path = tmp_path / f"{name}.rrd"
        sink = FilteredSink(RerunSink(open_recording(name, save=path)), keep)
        sink.log_frame(layers)
        sink.close()
        paths[name] = Recording(path)
    (_, vectors), = paths["all"].rows("world/ego/flow/gt", "Arrows3D:vectors")
    assert len(vectors) == 4
    assert "world/ego/flow/gt" not in paths["no_flow"].paths and "world/ego/occ/gt" in paths["no_flow"].paths


def test_the_render_has_a_bev_flow_panel_with_the_arrows():
    from occviz.layers.frame import sensor_layers
    from occviz.sinks.render import compose, frame_from_layers

    layers = sensor_layers(flow_frame())
    picture, panels = compose(frame_from_layers(layers), (1920, 1080))
    p = next(p for p in panels if p["name"] == "bev/flow")
    x, y, w, h = p["rect"]
    K, T = np.array(p["K"]), np.array(p["ego_from_camera"])
    # the car's arrows start at x 100..103, y 50..52: ego (0.2..1.6, -20..-18.8) m; look along the first one
    start = np.array([-40 + 0.4 * 100.5, -40 + 0.4 * 50.5, 4.0])
    q = T[:3, :3].T @ (start + (0.75 / 2, 0.5, 0) - T[:3, 3])  # half way along the arrow
    u, v = (K[:2, :2] @ q[:2] + K[:2, 2])
    patch = picture[int(v) + y - 2:int(v) + y + 3, int(u) + x - 2:int(u) + x + 3].reshape(-1, 3).astype(int)
    dim = (np.array([0, 150, 245]) * 2 // 5)  # the car's BEV colour, dimmed under the arrows
    assert (np.abs(patch - dim).sum(1) > 80).any()  # something brighter than the dimmed car: an arrow


@pytest.mark.parametrize("layer", ["flow/gt"])
def test_viser_draws_the_arrows_from_each_voxel(layer):
    from occviz.layers.frame import sensor_layers
    from occviz.sinks.viser.scene import add_arrows

    layers = sensor_layers(flow_frame())

    class Scene:
        def add_line_segments(self, name, points, colors, **style):
            self.points = points
            return self

    s = Scene()
    add_arrows(s, "/occ/flow/gt", layers.arrows[layer])
    assert s.points.shape == (4, 2, 3)
    np.testing.assert_allclose(s.points[:, 1] - s.points[:, 0], [[0.75, 1.0, 0.0]] * 4, atol=1e-6)


def test_a_prediction_with_flow_gets_arrows_and_an_error_layer_on_its_true_positives():
    from types import SimpleNamespace

    from occmodel.eval.metrics import frame_metrics
    from occmodel.pipeline.frames import FrameScores
    from occviz.layers.frame import add_model_layers, sensor_layers

    frame = flow_frame()
    gt = frame.gt
    labels = gt.semantics.copy()
    labels[100:104, 50:53, 4] = FREE  # the car's top layer missed: those voxels are no true positives
    labels[150, 150, 3] = 4  # a false positive, moving in the prediction
    flow = gt.flow.copy()
    flow[150, 150, 3] = (2.0, 0.0)
    flow[100:104, 50:53, 2:4] += (0.5, 0.0)  # the car's flow 0.5 m/s off
    pred = SimpleNamespace(labels=labels, flow=flow, fused=None, levels=[])
    mask = np.ones(labels.shape, bool)
    layers = sensor_layers(frame)
    add_model_layers(layers, frame, pred, mask, FrameScores(metrics=frame_metrics(labels, gt.semantics, mask)))
    tp = (labels != FREE) & (gt.semantics != FREE) & mask
    err = layers.voxels["flow/error"]
    assert {tuple(i) for i in err.indices} == {tuple(i) for i in np.argwhere(tp)}
    car = {tuple(c) for i, c in zip(err.indices, err.colors) if 100 <= i[0] < 104 and 50 <= i[1] < 53}
    still = {tuple(c) for i, c in zip(err.indices, err.colors) if not (100 <= i[0] < 104 and 50 <= i[1] < 53)}
    assert len(car) == 1 and len(still) == 1 and car != still  # 0.5 m/s off vs exact
    arrows = layers.arrows["flow/pred"]
    # the car's 4 blocks (their highest moving voxel now at z 3) and the false positive's block
    want = hand_count(labels, flow)
    assert len(want) == 5 and len(arrows) == 5


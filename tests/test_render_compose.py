"""The render picture: layout, sidecar panels, the strip, and the 3D views drawn where the layout says."""

import json

import numpy as np
import pytest

from occmodel import geometry
from occmodel.classes import FREE, PALETTE, class_id
from occmodel.runtime.errors import DataError
from occviz.layers.frame import Voxels, bev_image
from occviz.sinks.render.camera import camera_spec
from occviz.sinks.render.compose import (CAMERA_GRID, CameraView, RenderFrame, compose, frame_from_layers, layout,
                                         parse_size, sidecar_frame, strip_text)
from occviz.sinks.render.raster import BACKGROUND

SIZE = (1280, 720)
CAM_ORDER = ["cam_front_left", "cam_front", "cam_front_right", "cam_back_left", "cam_back", "cam_back_right"]


def overlaps(a, b):
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    return ax < bx + bw and bx < ax + aw and ay < by + bh and by < ay + ah


@pytest.mark.parametrize("size", [(1920, 1080), (1280, 720), (2560, 1440)])
@pytest.mark.parametrize("model_b", [None, "b"])
def test_layout_rects_inside_ordered_and_disjoint(size, model_b):
    rects = layout(size, model_b)
    W, H = size
    for r in rects.values():
        x, y, w, h = r
        assert w > 0 and h > 0 and x >= 0 and y >= 0 and x + w <= W and y + h <= H
    names = list(rects)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not overlaps(rects[a], rects[b]), (a, b)
    cams = [rects[f"cam/{c}"] for c in CAM_ORDER]
    top, bottom = cams[:3], cams[3:]
    assert all(r[1] == top[0][1] for r in top) and all(r[1] == bottom[0][1] > top[0][1] for r in bottom)
    assert [r[0] for r in top] == sorted(r[0] for r in top) == [r[0] for r in bottom]  # left to right
    n3 = [k for k in names if k.startswith("3d/")]
    assert n3 == (["3d/gt", "3d/pred", "3d/errors"] if model_b is None else ["3d/gt", "3d/pred", "3d/models/b/pred", "3d/errors", "3d/compare"])
    assert [rects[k][0] for k in n3] == sorted(rects[k][0] for k in n3)
    assert rects["bev/gt"][2] == rects["bev/gt"][3]  # square


def test_parse_size():
    assert parse_size("1920x1080") == (1920, 1080) and parse_size((1280, 720)) == (1280, 720)
    for bad in ("1920", "axb", "640x360", "1920x1080x3"):
        with pytest.raises(DataError, match="--size"):
            parse_size(bad)
    assert parse_size("1281x721") == (1281, 721)
    with pytest.raises(DataError, match="even"):
        parse_size("1281x721", even=True)


def labels_with_block():
    lab = np.full(geometry.GRID_SHAPE, FREE, np.uint8)
    lab[:, :, 1] = class_id("driveable_surface")
    lab[120:130, 95:105, 2:8] = class_id("car")  # ahead of the ego
    return lab


def voxels(lab):
    ijk = np.argwhere(lab != FREE)
    return Voxels(ijk.astype(np.int32), (0.4, 0.4, 0.4), PALETTE[lab[lab != FREE]])


def a_frame(with_cams=True, **kw):
    lab = labels_with_block()
    K = np.array([[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]])
    cams = {}
    if with_cams:
        for i, ch in enumerate(sum(CAMERA_GRID, ())):
            img = np.zeros((900, 1600, 3), np.uint8)
            img[:, :, 0] = 10 * (i + 1)  # each camera its own red: tells the cells apart
            cams[ch] = CameraView(img, K, np.eye(4))
    v = voxels(lab)
    return RenderFrame("tok0", 1_532_402_927_647_951, "scene-0061", 4, cams, gt=v, pred=v, errors=None,
                       bev_gt=bev_image(lab), bev_pred=bev_image(lab), iou=0.5, miou=0.25, **kw)


def test_compose_draws_panels_where_the_sidecar_says():
    frame = a_frame()
    img, panels = compose(frame, SIZE)
    assert img.shape == (SIZE[1], SIZE[0], 3) and img.dtype == np.uint8
    by = {p["name"]: p for p in panels}
    assert list(by) == ["3d/gt", "3d/pred", "3d/errors", *[f"cam/{c}" for c in CAM_ORDER], "bev/gt", "bev/pred"]
    json.dumps(sidecar_frame(frame, panels))  # plain JSON
    for p in panels:
        assert len(p["rect"]) == 4 and np.array(p["K"]).shape == (3, 3) and np.array(p["ego_from_camera"]).shape == (4, 4)
    # camera cells: each shows its own image, in the documented order
    for i, ch in enumerate(sum(CAMERA_GRID, ())):
        x, y, w, h = by[f"cam/{ch.lower()}"]["rect"]
        assert w / h == pytest.approx(16 / 9, rel=0.02)
        assert abs(int(img[y + h // 2, x + w // 2, 0]) - 10 * (i + 1)) <= 1
        K = np.array(by[f"cam/{ch.lower()}"]["K"])
        assert K[0, 0] == pytest.approx(1266.0 * w / 1600, rel=1e-6)
    # the car block, projected with the 3D panel's own K / pose, lands on car-coloured pixels
    car = PALETTE[class_id("car")].astype(float)
    centre = geometry.voxel_centers(np.array([[125, 100, 8]]))[0] - (0, 0, 0.2)  # its top face's centre
    for name in ("3d/gt", "3d/pred"):
        p = by[name]
        K, T = np.array(p["K"]), np.array(p["ego_from_camera"])
        c = np.linalg.inv(T) @ np.r_[centre, 1]
        u, v = (K @ c[:3])[:2] / c[2]
        x, y, w, h = p["rect"]
        assert 0 <= u < w and 0 <= v < h
        px = img[y + int(round(v)), x + int(round(u))].astype(float)
        f = px.sum() / car.sum()
        assert f > 0.3 and np.abs(px - f * car).max() <= 2, px
    # no errors given: that panel is empty but for its message
    x, y, w, h = by["3d/errors"]["rect"]
    assert (img[y + h // 4, x + 5 : x + w - 5] == BACKGROUND).all()
    # BEV panels: orthographic, the grid's front-left corner at the panel's top-left
    b = by["bev/gt"]
    assert b["projection"] == "orthographic"
    K, T = np.array(b["K"]), np.array(b["ego_from_camera"])
    xc = np.linalg.inv(T) @ np.array([40.0, 40.0, 0.0, 1.0])
    assert np.allclose(K[:2, :2] @ xc[:2] + K[:2, 2], [-0.5, -0.5])


def test_missing_cameras_and_second_model():
    frame = a_frame(with_cams=False, model_b="b", pred_b=voxels(labels_with_block()))
    img, panels = compose(frame, SIZE, camera_spec("top"))
    names = [p["name"] for p in panels]
    assert "3d/models/b/pred" in names and "3d/compare" in names and "bev/models/b/pred" in names
    missing = [p for p in panels if p["name"].startswith("cam/")]
    assert len(missing) == 6 and all(p["K"] is None for p in missing)
    assert "mIoU 25.0 %" in strip_text(frame) and "b -" in strip_text(frame)


def test_orbit_views_change_over_the_video():
    frame = a_frame(with_cams=False)
    a, pa = compose(frame, SIZE, camera_spec("orbit"), 0, 8)
    b, pb = compose(frame, SIZE, camera_spec("orbit"), 3, 8)
    x, y, w, h = pa[0]["rect"]
    assert pa[0]["ego_from_camera"] != pb[0]["ego_from_camera"]
    assert not np.array_equal(a[y:y + h, x:x + w], b[y:y + h, x:x + w])


def test_strip_text_fields():
    t = strip_text(a_frame(with_cams=False, rayiou=0.3125))
    assert "scene-0061" in t and "frame 4" in t and "1532402927.647951" in t and "IoU 50.0 %" in t and "RayIoU 31.2 %" in t


def test_a_comparison_strip_gives_both_models_scores_in_percent():
    t = strip_text(a_frame(with_cams=False, model_b="b", iou_b=0.375, miou_b=0.125, rayiou=0.5, rayiou_b=0.0625))
    assert "IoU 50.0 % | b 37.5 %" in t and "mIoU 25.0 % | b 12.5 %" in t and "RayIoU 50.0 % | b 6.2 %" in t


def bev_from_voxels(ijk: np.ndarray, colors: np.ndarray, scale: int = 2) -> np.ndarray:
    """The colour of the topmost voxel of each column, ego +x up and +y left, each cell scale x scale pixels,
    written from a voxel list (the viewer's bev_image works on the dense labels)."""
    nx, ny = geometry.GRID_SHAPE[:2]
    img = np.full((nx, ny, 3), 30, np.uint8)  # an empty column's grey
    top = {}
    for (i, j, k), c in zip(ijk.tolist(), np.asarray(colors, np.uint8).tolist()):
        if (i, j) not in top or k > top[(i, j)][0]:
            top[(i, j)] = (k, c)
    for (i, j), (_, c) in top.items():
        img[nx - 1 - i, ny - 1 - j] = c
    return np.repeat(np.repeat(img, scale, 0), scale, 1)


def test_the_viewer_bev_is_the_topmost_voxel_of_each_column():
    rng = np.random.default_rng(1)
    lab = np.full(geometry.GRID_SHAPE, FREE, np.uint8)
    m = rng.random(lab.shape) < 0.05
    lab[m] = rng.integers(0, 17, int(m.sum()))
    v = voxels(lab)
    assert np.array_equal(bev_from_voxels(v.indices, v.colors), bev_image(lab))


def test_frame_from_layers_maps_the_viewer_layers():
    from occviz.layers.frame import ERROR_COLORS, CameraLayers, FrameLayers, Points

    def vs(ijk, color):
        ijk = np.array(ijk, np.int32).reshape(-1, 3)
        return Voxels(ijk, (0.4,) * 3, np.broadcast_to(np.array(color, np.uint8), ijk.shape).copy())

    empty = Points(np.zeros((0, 2), np.float32), np.zeros((0, 3), np.uint8))
    K = np.array([[800.0, 0, 800], [0, 800, 450], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = (1.5, 0.2, 1.6)
    cams = {ch: CameraLayers(ch, pose, K, np.zeros((900, 1600, 3), np.uint8), (900, 1600), empty) for ch in sum(CAMERA_GRID, ())}
    cams["CAM_FRONT"].overlays["overlay/pred"] = np.full((900, 1600, 3), 77, np.uint8)
    layers = FrameLayers(2, "tok", "scene-x", 123_000_000, np.eye(4), cams, Points(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)))
    layers.models = ["model a", "B!"]
    layers.voxels.update({
        "gt": vs([[1, 1, 1], [2, 2, 2]], (1, 2, 3)), "pred": vs([[1, 1, 1], [3, 3, 3]], (4, 5, 6)),
        "errors/tp": vs([[1, 1, 1], [5, 5, 5]], ERROR_COLORS["tp"]), "errors/fp": vs([[3, 3, 3]], ERROR_COLORS["fp"]),
        "errors/fn": vs([[2, 2, 2]], ERROR_COLORS["fn"]), "errors/wrong_class": vs([[5, 5, 5]], ERROR_COLORS["wrong_class"]),
        "models/B/pred": vs([[7, 7, 7]], (9, 9, 9)), "compare/both_wrong": vs([[8, 8, 8]], (150, 20, 20)),
    })
    layers.images.update({"bev/gt": np.zeros((400, 400, 3), np.uint8), "bev/models/B/pred": np.ones((400, 400, 3), np.uint8)})
    layers.scalars.update({"metrics/iou": 0.5, "metrics/miou": 0.25, "metrics/models/B/miou": 0.125})
    rf = frame_from_layers(layers, camera_image="overlay/pred")
    assert (rf.sample_token, rf.scene, rf.index, rf.timestamp_us) == ("tok", "scene-x", 2, 123_000_000)
    assert rf.model == "model a" and rf.model_b == "B" and rf.miou_b == 0.125 and rf.iou == 0.5
    assert rf.pred_b is layers.voxels["models/B/pred"] and rf.bev_pred_b is layers.images["bev/models/B/pred"]
    assert len(rf.compare) == 1 and rf.bev_pred is None
    # errors: one colour per voxel, the class error over the true positive at (5,5,5)
    got = {tuple(i): tuple(c) for i, c in zip(rf.errors.indices.tolist(), rf.errors.colors.tolist())}
    assert got == {(1, 1, 1): tuple(ERROR_COLORS["tp"]), (3, 3, 3): tuple(ERROR_COLORS["fp"]),
                   (2, 2, 2): tuple(ERROR_COLORS["fn"]), (5, 5, 5): tuple(ERROR_COLORS["wrong_class"])}
    assert rf.cameras["CAM_FRONT"].image[0, 0, 0] == 77 and rf.cameras["CAM_BACK"].image[0, 0, 0] == 0
    img, panels = compose(rf, SIZE)
    by = {p["name"]: p for p in panels}
    assert "3d/models/B/pred" in by and np.allclose(by["cam/cam_back"]["ego_from_camera"], pose)

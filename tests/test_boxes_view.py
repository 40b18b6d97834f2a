"""Boxes shown: on the real keyframe with boxes added by hand, each camera's wireframe against the
devkit's chain and ``view_points`` written out here (box in the global frame -> ego pose at the camera's
time -> calibrated sensor -> K @ p, divided by depth); the Rerun recording holds those strips and the
3D boxes; Viser draws every edge; the render has the box colour where the projected edges are."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from occmodel.data.frame import Box
from occmodel.data.nuscenes import NuScenes
from test_boxes_reader import annotated, root, tok  # noqa: F401 (fixtures: the real keyframe with hand-written annotations)

SAMPLE = "ca9a282c9e77460f8360f564131a8af5"
CAR = np.array([0, 150, 245])  # Occ3D's car colour (the palette), what vehicle.car boxes are drawn in
# the devkit's Box.render: front face, back face, the four joining them (corner order of Box.corners)
EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def quat_matrix(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def devkit_corners(center, wlh, R):
    """Box.corners(): (3, 8) in the devkit's order."""
    w, l, h = wlh
    x = l / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    y = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    z = h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    return R @ np.vstack([x, y, z]) + np.asarray(center, float)[:, None]


def view_points(points, K):
    """The devkit's view_points(points, K, normalize=True)."""
    pad = np.eye(4)
    pad[:3, :3] = K
    p = pad @ np.vstack([points, np.ones((1, points.shape[1]))])
    return p[:3] / p[2:3]


class Tables:
    """The keyframe's poses and calibrations read from the JSON, not through the reader."""

    def __init__(self, root):
        load = lambda t: json.loads((root / "v1.0-mini" / f"{t}.json").read_text())  # noqa: E731
        sensors = {s["token"]: s["channel"] for s in load("sensor")}
        self.calib = {c["token"]: c for c in load("calibrated_sensor")}
        poses = {p["token"]: p for p in load("ego_pose")}
        self.sd = {}
        for r in load("sample_data"):
            if r["sample_token"] == SAMPLE and r["is_key_frame"]:
                c = self.calib[r["calibrated_sensor_token"]]
                self.sd[sensors[c["sensor_token"]]] = (poses[r["ego_pose_token"]], c)

    def to_global(self, xyz_ego):
        pose, _ = self.sd["LIDAR_TOP"]
        return quat_matrix(pose["rotation"]) @ xyz_ego + np.array(pose["translation"])

    def box_global(self, box: Box):
        pose, _ = self.sd["LIDAR_TOP"]
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        R = quat_matrix(pose["rotation"]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        return devkit_corners(self.to_global(box.center), box.size, R)

    def in_camera(self, channel, corners_global):
        """get_sample_data's chain: translate by minus the ego pose, rotate by its inverse; the same for
        the calibrated sensor."""
        pose, cs = self.sd[channel]
        p = quat_matrix(pose["rotation"]).T @ (corners_global - np.array(pose["translation"])[:, None])
        return quat_matrix(cs["rotation"]).T @ (p - np.array(cs["translation"])[:, None])


def car(center, yaw, token="a1"):
    return Box(token=token, instance_token="inst" + token, category="vehicle.car", center=np.array(center, float),
               size=np.array([1.9, 4.5, 1.6]), yaw=yaw, velocity=np.array([3.0, -1.0]))


@pytest.fixture(scope="module")
def scene(real_nuscenes_root):
    """The real keyframe with two cars: one 12 m ahead (wholly in CAM_FRONT's view), one beside the ego
    that reaches behind the front cameras (its edges cross their image planes)."""
    from occviz.layers.frame import sensor_layers

    frame = NuScenes(real_nuscenes_root).frame(SAMPLE)
    frame.boxes = [car([12.0, 1.0, 0.8], 0.4), car([2.0, 2.5, 0.8], 0.1, "b2")]
    return frame, sensor_layers(frame), Tables(real_nuscenes_root)


def expected_segments(tables, channel, box, hw):
    """The devkit's projected edges of ``box`` on ``channel``: None where box_in_image (ANY) is false;
    edges with a corner nearer than 0.1 m cut at that depth."""
    cam = tables.in_camera(channel, tables.box_global(box))
    uv = view_points(cam, tables.sd[channel][1]["camera_intrinsic"])[:2]
    h, w = hw
    visible = (uv[0] > 0) & (uv[0] < w) & (uv[1] > 0) & (uv[1] < h) & (cam[2] > 1)
    if not visible.any():
        return None
    out = []
    for i, j in EDGES:
        a, b = cam[:, i], cam[:, j]
        if a[2] < 0.1 and b[2] < 0.1:
            continue
        if a[2] < 0.1:
            a = a + (0.1 - a[2]) / (b[2] - a[2]) * (b - a)
        if b[2] < 0.1:
            b = b + (0.1 - b[2]) / (a[2] - b[2]) * (a - b)
        out.append(view_points(np.stack([a, b], 1), tables.sd[channel][1]["camera_intrinsic"])[:2].T)
    return np.array(out)


def test_wireframes_are_the_devkits_projected_corners_on_every_camera(scene):
    frame, layers, tables = scene
    for ch, cam in layers.cameras.items():
        want = [expected_segments(tables, ch, b, cam.image_hw) for b in frame.boxes]
        want = np.concatenate([w for w in want if w is not None]) if any(w is not None for w in want) else np.zeros((0, 2, 2))
        got = cam.lines["boxes"].segments
        np.testing.assert_allclose(got, want, atol=1e-2, err_msg=ch)  # float32 pixels
    # CAM_FRONT: the far car whole (12 edges); of the near one the front face (4) and the 4 edges that
    # leave it, cut at the plane; its back face lies behind the camera
    assert len(layers.cameras["CAM_FRONT"].lines["boxes"]) == 12 + 8


def test_the_near_box_is_cut_in_front_of_the_camera(scene):
    frame, _, tables = scene
    cam = tables.in_camera("CAM_FRONT", tables.box_global(frame.boxes[1]))
    assert (cam[2] < 0.1).any() and (cam[2] > 1).any()  # the case the cut is for


def test_the_recording_holds_the_strips_and_the_boxes(scene, tmp_path):
    from rrdutil import Recording

    from occviz.sinks.rerun.sink import RerunSink, open_recording

    frame, layers, _ = scene
    path = tmp_path / "boxes.rrd"
    sink = RerunSink(open_recording("boxes", save=path))
    sink.log_frame(layers)
    sink.close()
    rec = Recording(path)
    for ch, cam in layers.cameras.items():
        (_, strips), = rec.rows(f"world/ego/{ch.lower()}/boxes", "LineStrips2D:strips")
        np.testing.assert_allclose(np.array(strips, float).reshape(-1, 2, 2), cam.lines["boxes"].segments, atol=1e-4)
    (_, centers), = rec.rows("world/ego/boxes", "Boxes3D:centers")
    np.testing.assert_allclose(centers, [b.center for b in frame.boxes], atol=1e-5)
    (_, halves), = rec.rows("world/ego/boxes", "Boxes3D:half_sizes")
    np.testing.assert_allclose(halves, [[2.25, 0.95, 0.8]] * 2, atol=1e-6)  # length, width, height halves
    (_, quats), = rec.rows("world/ego/boxes", "Boxes3D:quaternions")
    np.testing.assert_allclose(quats[0], [0, 0, math.sin(0.2), math.cos(0.2)], atol=1e-6)  # yaw 0.4 about z (xyzw)
    (_, labels), = rec.rows("world/ego/boxes", "Boxes3D:labels")
    assert labels == ["vehicle.car insta1", "vehicle.car instb2"]  # category and the instance token's first characters
    (_, vectors), = rec.rows("world/ego/boxes/velocity", "Arrows3D:vectors")
    np.testing.assert_allclose(vectors, [[3.0, -1.0, 0.0]] * 2, atol=1e-6)


def test_viser_draws_every_edge_and_the_velocity(scene):
    from occviz.sinks.viser.scene import add_boxes

    frame, layers, tables = scene

    class Scene:
        def add_line_segments(self, name, points, colors, **style):
            self.got = (name, points, colors)
            return self

    s = Scene()
    add_boxes(s, "/boxes", layers.boxes)
    name, points, colors = s.got
    assert name == "/boxes" and points.shape == (2 * 12 + 2, 2, 3)
    for n, box in enumerate(frame.boxes):
        c = devkit_corners(box.center, box.size, quat_matrix([math.cos(box.yaw / 2), 0, 0, math.sin(box.yaw / 2)])).T
        np.testing.assert_allclose(points[12 * n:12 * (n + 1)], [[c[i], c[j]] for i, j in EDGES], atol=1e-5)
    np.testing.assert_allclose(points[24:, 1] - points[24:, 0], [[3.0, -1.0, 0.0]] * 2, atol=1e-6)
    assert (colors[:24] == CAR).all()


def test_the_render_has_the_box_colour_on_the_projected_edges(scene):
    from occviz.sinks.render import compose, frame_from_layers

    frame, layers, tables = scene
    for cam in layers.cameras.values():
        cam.image = np.zeros((*cam.image_hw, 3), np.uint8)  # black pictures: the edge colour stands out
    rf = frame_from_layers(layers)
    picture, panels = compose(rf, (1920, 1080))
    panel = next(p for p in panels if p["name"] == "cam/cam_front")
    x0, y0, w, h = panel["rect"]
    sx = w / 1600
    hits = []
    for seg in expected_segments(tables, "CAM_FRONT", frame.boxes[0], (900, 1600)):
        mid = (seg[0] + seg[1]) / 2
        u, v = (mid + 0.5) * sx - 0.5
        patch = picture[int(round(v)) + y0 - 1:int(round(v)) + y0 + 2, int(round(u)) + x0 - 1:int(round(u)) + x0 + 2]
        hits.append(bool((np.abs(patch.reshape(-1, 3).astype(int) - CAR).sum(1) < 60).any()))
    assert sum(hits) >= 11, hits  # an edge may run under another one's line or the caption
    # the 3D ground-truth panel: the far car's top-front edge midpoint seen by that panel's camera
    p3 = next(p for p in panels if p["name"] == "3d/gt")
    K, T = np.array(p3["K"]), np.array(p3["ego_from_camera"])
    box = frame.boxes[0]
    c = devkit_corners(box.center, box.size, quat_matrix([math.cos(box.yaw / 2), 0, 0, math.sin(box.yaw / 2)]))
    mid = (c[:, 0] + c[:, 1]) / 2
    q = T[:3, :3].T @ (mid - T[:3, 3])
    u, v = (K @ q)[:2] / q[2]
    x0, y0 = p3["rect"][:2]
    patch = picture[int(round(v)) + y0 - 1:int(round(v)) + y0 + 2, int(round(u)) + x0 - 1:int(round(u)) + x0 + 2]
    assert (np.abs(patch.reshape(-1, 3).astype(int) - CAR).sum(1) < 60).any()


def test_a_session_switches_the_boxes_and_their_wireframes_off(scene, tmp_path):
    from rrdutil import Recording

    from occviz.layers.names import layer_predicate
    from occviz.sessions import parse_session
    from occviz.sinks.filtered import FilteredSink
    from occviz.sinks.rerun.sink import RerunSink, open_recording

    _, layers, _ = scene
    s = parse_session('[select]\nscenes = ["first"]\n[view]\nbackend = "rerun"\nlayers = ["camera", "lidar"]\n')
    path = tmp_path / "off.rrd"
    sink = FilteredSink(RerunSink(open_recording("off", save=path)), layer_predicate(s.layers))
    sink.log_frame(layers)
    sink.close()
    paths = Recording(path).paths
    assert "world/ego/cam_front/image" in paths and not [p for p in paths if p.endswith("boxes") or "boxes/" in p]
    assert parse_session('[select]\nscenes = ["first"]\n[view]\nlayers = ["boxes", "flow"]\n').layers == ("boxes", "flow")  # names a session may list


def test_the_viser_page_shows_the_tables_boxes_and_its_checkbox_hides_them(annotated):
    from test_boxes_reader import SAMPLE as KEY

    from occviz.pipeline.show import viser_app

    root, rows, _ = annotated
    ds = NuScenes(root)
    app = viser_app(ds, "scene-0061", None, port=0)
    app.serve()
    try:
        shown = app.nodes._shown["boxes"]
        assert "/boxes" in app.nodes.names() and shown.handle.visible  # ticked by default
        on_key = [r for r in rows if r["sample_token"] == KEY]
        assert len(app.frame(0).layers.boxes) == len(on_key) == 4
        # the camera images (frustums, camera panel) carry the wireframes: car A's edges, projected here
        vf = app.frame(0)
        drawn, plain = vf.camera_image("CAM_FRONT", None, True), vf.camera_image("CAM_FRONT", None, False)
        t = Tables(root)
        a1 = next(r for r in rows if r["token"] == tok("A1"))
        cam = t.in_camera("CAM_FRONT", devkit_corners(a1["translation"], a1["size"], quat_matrix(a1["rotation"])))
        uv = view_points(cam, t.sd["CAM_FRONT"][1]["camera_intrinsic"])[:2].T
        s = drawn.shape[1] / 1600
        near_car = lambda img, u, v: (np.abs(img[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).astype(int) - CAR).sum(1) < 60).any()  # noqa: E731
        mids = [tuple(int(round(c)) for c in ((uv[i] + uv[j]) / 2 + 0.5) * s - 0.5) for i, j in EDGES]
        assert sum(near_car(drawn, u, v) for u, v in mids) >= 11 and sum(near_car(plain, u, v) for u, v in mids) <= 2
        app.toggles["boxes"].value = False
        app.refresh()
        assert not app.nodes._shown["boxes"].handle.visible
        assert app.errors == []
    finally:
        app.stop()


def test_occviz_render_draws_the_tables_boxes_on_the_cameras(annotated, tmp_path):
    """The whole path: tables -> reader -> layers -> ``occviz render``; the car's edges, projected here from
    its sample_annotation row by the devkit's chain, are car-coloured in the picture's CAM_FRONT panel."""
    import cv2
    from typer.testing import CliRunner

    from occviz.cli import app

    root, rows, _ = annotated
    out = tmp_path / "frame.png"
    r = CliRunner().invoke(app, ["render", SAMPLE, "--dataroot", str(root), "--no-model", "--overlay", "none", "--out", str(out)])
    assert r.exit_code == 0, r.output
    picture = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    panel = next(p for p in json.loads(out.with_suffix(".json").read_text())["frames"][0]["panels"] if p["name"] == "cam/cam_front")
    x0, y0, w, _ = panel["rect"]
    t = Tables(root)
    a1 = next(r for r in rows if r["token"] == tok("A1"))  # car A on the keyframe
    cam = t.in_camera("CAM_FRONT", devkit_corners(a1["translation"], a1["size"], quat_matrix(a1["rotation"])))
    assert (cam[2] > 1).all()  # wholly in front: every edge drawn uncut
    uv = view_points(cam, t.sd["CAM_FRONT"][1]["camera_intrinsic"])[:2].T
    s = w / 1600
    hits = 0
    for i, j in EDGES:
        u, v = ((uv[i] + uv[j]) / 2 + 0.5) * s - 0.5
        patch = picture[int(round(v)) + y0 - 1:int(round(v)) + y0 + 2, int(round(u)) + x0 - 1:int(round(u)) + x0 + 2]
        hits += bool((np.abs(patch.reshape(-1, 3).astype(int) - CAR).sum(1) < 60).any())
    assert hits >= 11


def test_a_frame_without_boxes_clears_the_previous_frames(scene, tmp_path):
    import dataclasses

    from rrdutil import Recording

    from occviz.sinks.rerun.sink import RerunSink, open_recording

    _, layers, _ = scene
    path = tmp_path / "two.rrd"
    sink = RerunSink(open_recording("two", save=path))
    sink.log_frame(layers)
    sink.log_frame(dataclasses.replace(layers, index=1, boxes=None))  # the next keyframe has no boxes
    sink.close()
    rec = Recording(path)
    for p in ("world/ego/boxes", "world/ego/boxes/velocity", "world/ego/cam_front/boxes"):
        assert rec.frames(p, "Clear:is_recursive") == [1], p  # not left on screen from frame 0

"""The Viser app driven without a browser: GUI handles moved from the test (and from websocket clients,
as a browser moves them), the scene checked as a connected client receives it."""

from __future__ import annotations

import random
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

from occmodel.classes import CLASS_NAMES, FREE
from occmodel.data.nuscenes import NuScenes
from occviz.layers import names
from occviz.pipeline.show import viser_app
from occviz.sinks.viser import ViserApp, layer_label
from occviz.sinks.viser.frames import select
from occviz.sinks.viser.probe import ViserProbe
from occviz.sinks.viser.scene import node_name
from netutil import own_non_loopback_ipv4, refused
from viewer_support import start_serving, stop, torch_threads
from conftest import refused_choice, run_cli


@pytest.fixture(scope="module")
def ds(small_dataset):
    return NuScenes(small_dataset)


@pytest.fixture(scope="module")
def app(ds, tiny_predictor):
    with torch_threads(1):  # the app infers on its own threads; the setting is per process
        a = viser_app(ds, ds.scenes[0].name, tiny_predictor, port=0)  # the default host: what a user gets
        a.serve()
        yield a
        a.stop()


@pytest.fixture()
def probe(app):
    p = ViserProbe("127.0.0.1", app.server.get_port())
    assert p.wait_for(lambda pb: pb.replayed, 20)
    yield p
    p.close()


def expected_nodes(app: ViserApp) -> dict[str, int | None]:
    """Visible node -> instance count (None for non-voxel nodes) that the GUI state asks for, given the
    layers the app described (those are checked against the files and the model in truth() below)."""
    i = app.current_index()
    vf = app.frame(i)
    out = {}
    for layer, box in app.toggles.items():
        if not box.value:
            continue
        if layer in ("camera", "lidar"):
            out.update(dict.fromkeys(app.layer_nodes(layer, vf)))
        elif layer in vf.layers.voxels:
            n = len(select(vf, layer, app.mask_mode.value, app.class_filter.value))
            if n:
                out[node_name(layer)] = n
        elif layer in vf.layers.points and len(vf.layers.points[layer].positions):
            out[node_name(layer)] = None  # a point cloud: no instances
    return out


def visible(probe: ViserProbe) -> dict[str, int | None]:
    return {k: v.instances for k, v in probe.snapshot().items() if v.visible}


def expect_scene(probe: ViserProbe, want: dict, timeout_s: float = 30.0) -> None:
    ok = probe.wait_for(lambda pb: {k: v.instances for k, v in pb.nodes.items() if v.visible and not v.virtual} == want, timeout_s)
    assert ok, f"client scene {visible(probe)} != expected {want}"


def settle(app: ViserApp, probe: ViserProbe) -> None:
    assert app.wait_idle(60)
    app.refresh()
    expect_scene(probe, expected_nodes(app))


def set_toggles(app: ViserApp, on: set[str]) -> None:
    for layer, box in app.toggles.items():
        box.value = layer in on


# --- serving -----------------------------------------------------------------------------------------
def test_serves_the_page_on_loopback_and_nowhere_else(app):
    port = app.server.get_port()
    html = urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=10).read().decode()
    assert "<html" in html.lower()
    ip = own_non_loopback_ipv4()
    if ip is None:
        pytest.skip("this machine has no non-loopback IPv4 address to try")
    assert refused(ip, port), f"the page answers on {ip}:{port}; it should be reachable on 127.0.0.1 only"


def truth(ds, predictor, index: int) -> dict[str, int]:
    """Voxel counts of a keyframe computed here, from labels.npz and the model itself: not from the app."""
    token = ds.sample_tokens(ds.scenes[0].name)[index]
    frame = ds.frame(token)
    with np.load(ds.dataroot / "gts" / ds.scenes[0].name / token / "labels.npz") as z:
        gt, mask = z["semantics"], z["mask_camera"].astype(bool)
    pred = predictor.predict(frame).labels
    return {"gt": int((gt != FREE).sum()), "pred": int((pred != FREE).sum()),
            "errors/fp": int(((pred != FREE) & (gt == FREE) & mask).sum()),
            "errors/fn": int(((pred == FREE) & (gt != FREE) & mask).sum())}


def test_the_described_layers_are_the_files_and_the_model(app, ds, tiny_predictor):
    """The layers every other test compares the page with hold what the data and the model say."""
    for i in (0, 1):
        v = app.frame(i).layers.voxels
        assert {k: len(v[k]) for k in ("gt", "pred", "errors/fp", "errors/fn")} == truth(ds, tiny_predictor, i)


def test_first_frame_shows_the_default_layers(app, probe, ds, tiny_predictor):
    assert app.current_index() == 0
    nodes = visible(probe)
    assert "/cam_front" in nodes and "/occ/pred" in nodes and "/occ/gt" not in nodes
    assert nodes["/occ/pred"] == truth(ds, tiny_predictor, 0)["pred"] > 0


def test_every_layer_has_a_checkbox(app, tiny_predictor):
    depth = tiny_predictor.decoder_depth
    want = {"camera", "lidar", "gt", "mask_camera", "mask_lidar", "input", "pred", "errors/tp", "errors/fp", "errors/fn",
            "errors/wrong_class", *(f"levels/{k}/{s}" for k in range(depth) for s in ("generated", "kept", "pruned")),
            "errors/fn/not_generated", *(f"errors/fn/pruned/{k}" for k in range(depth)), "errors/fn/head_free",
            *names.RAY_LAYERS, "boxes", "flow/gt", "flow/pred", "flow/error"}
    assert set(app.toggles) == want
    assert len({layer_label(x) for x in want}) == len(want)  # labels unique: a client can address each one


def test_no_layer_node_lies_under_another_layers_node(app):
    # Viser nodes form a tree: a layer under another one would vanish when that one is hidden or redrawn
    names = [node_name(layer) for layer in app.toggles]
    assert not [(a, b) for a in names for b in names if b.startswith(a + "/")]


# --- toggles, filters ---------------------------------------------------------------------------------
def test_toggles_show_and_hide_each_layer(app, probe):
    app.show_frame(0)
    for layer in app.toggles:
        set_toggles(app, {layer})
        settle(app, probe)
        name = node_name(layer)
        L = app.frame(0).layers
        if layer in ("camera", "lidar") or len(L.voxels.get(layer, [])) or (layer in L.points and len(L.points[layer].positions)):
            assert name in visible(probe), layer
        set_toggles(app, set())
        settle(app, probe)
        assert name not in visible(probe), f"{layer} still shown after unticking it"
    assert app.errors == []


def test_a_browser_click_toggles_a_layer(app, probe):
    set_toggles(app, {"camera"})
    settle(app, probe)
    probe.set_gui_value(layer_label("gt"), True)  # as the page sends it
    assert probe.wait_for(lambda pb: "/occ/gt" in pb.nodes and pb.nodes["/occ/gt"].visible, 30)
    assert app.toggles["gt"].value is True
    gt = app.frame(app.current_index()).layers.voxels["gt"]
    assert probe.snapshot()["/occ/gt"].instances == len(gt)


def test_mask_mode_keeps_pred_gt_errors_inside_the_mask(app, probe, ds):
    app.show_frame(1)
    set_toggles(app, {"gt", "pred", "errors/fp", "mask_camera"})
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].name)[1], index=1)
    pred = app.frame(1).layers.voxels["pred"]
    pred_dense = np.full(frame.gt.semantics.shape, FREE, np.uint8)
    pred_dense[tuple(pred.indices.T)] = pred.labels
    occ_gt = frame.gt.semantics != FREE
    for mode, mask in (("camera-visible", frame.gt.mask_camera), ("LiDAR-visible", frame.gt.mask_lidar)):
        app.mask_mode.value = mode
        settle(app, probe)
        nodes = visible(probe)
        assert nodes["/occ/gt"] == int((occ_gt & mask).sum())
        assert nodes["/occ/pred"] == int(((pred_dense != FREE) & mask).sum())
        assert nodes["/occ/mask_camera"] == int((occ_gt & frame.gt.mask_camera).sum())  # masks are not cut again
        fp = app.frame(1).layers.voxels["errors/fp"]
        assert nodes.get("/occ/errors/fp", 0) == int(mask[tuple(fp.indices.T)].sum())
    app.mask_mode.value = "all"
    settle(app, probe)
    assert visible(probe)["/occ/gt"] == int(occ_gt.sum())


def test_class_filter_keeps_voxels_of_that_class(app, probe, ds):
    app.show_frame(0)
    set_toggles(app, {"gt", "pred", "errors/fn", "input"})
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].name)[0], index=0)
    sem = frame.gt.semantics
    counts = np.bincount(sem[sem != FREE], minlength=17)
    cls = int(np.argmax(counts))  # the frame's most common class
    app.class_filter.value = CLASS_NAMES[cls]
    settle(app, probe)
    nodes = visible(probe)
    assert nodes["/occ/gt"] == int(counts[cls])
    pred = app.frame(0).layers.voxels["pred"]
    assert nodes.get("/occ/pred", 0) == int((pred.labels == cls).sum())
    fn = app.frame(0).layers.voxels["errors/fn"]  # missed voxels: GT says cls there, prediction says free
    assert nodes.get("/occ/errors/fn", 0) == int((sem[tuple(fn.indices.T)] == cls).sum())
    assert nodes["/occ/input"] == len(app.frame(0).layers.voxels["input"])  # unlabelled: not filtered
    app.class_filter.value = "all classes"
    settle(app, probe)


# --- frame changes -------------------------------------------------------------------------------------
def test_fifty_frame_changes_replace_nodes_and_never_accumulate(app, probe):
    set_toggles(app, {"camera", "lidar", "gt", "pred", "errors/tp", "errors/fp", "levels/0/kept", "levels/1/pruned"})
    seen_counts = set()
    order = [1, 2, 0, 2, 1] * 10
    for i in order:
        app.show_frame(i)
        want = expected_nodes(app)
        expect_scene(probe, want)
        seen_counts.add(len(probe.nodes))
        assert probe.snapshot()["/occ/gt"].instances == len(app.frame(i).layers.voxels["gt"])
    assert len(seen_counts) == 1, f"node count changed across frame changes: {seen_counts}"
    # a client connecting now is sent the current scene, not the history of 50 frames
    with ViserProbe("127.0.0.1", app.server.get_port()) as late:
        assert late.wait_for(lambda pb: pb.replayed, 20)
        expect_scene(late, expected_nodes(app))
        assert len(late.nodes) == len(probe.nodes)
    assert app.errors == []


def test_slider_from_the_browser_changes_frame_and_info(app, probe):
    set_toggles(app, {"gt"})
    app.show_frame(0)
    probe.set_gui_value("frame", 2)
    assert probe.wait_for(lambda pb: pb.nodes.get("/occ/gt") is not None and pb.nodes["/occ/gt"].instances == len(app.frame(2).layers.voxels["gt"]), 30)
    assert app.current_index() == 2
    assert app.wait_idle(30)
    assert "keyframe 2" in app.info.content


def test_eight_clients_and_two_hundred_rapid_slider_moves(app):
    set_toggles(app, {"camera", "gt", "pred", "errors/fn"})
    probes = [ViserProbe("127.0.0.1", app.server.get_port()) for _ in range(8)]
    try:
        assert all(p.wait_for(lambda pb: pb.replayed, 30) for p in probes)
        rng = random.Random(0)
        moves = [rng.choice([0, 1, 2]) for _ in range(199)] + [1]

        def drive(k: int) -> None:  # four clients move the slider at once, as fast as they can send
            for n, v in enumerate(moves):
                if n % 4 == k:
                    probes[k].set_gui_value("frame", v)

        threads = [threading.Thread(target=drive, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        # The server may still be handling sent moves: wait until the slider has been still for a while.
        last, still_since = None, None
        while still_since is None or time.monotonic() - still_since < 2.0:
            assert app.wait_idle(60)
            v = app.frame_slider.value
            if v != last:
                last, still_since = v, time.monotonic()
            time.sleep(0.1)
        final = app.current_index()
        app.refresh()
        want = expected_nodes(app)
        for k, p in enumerate(probes):
            expect_scene(p, want, timeout_s=60)
            assert p.error is None
            if k >= 4:  # watching clients show the server's slider; a mover may keep its own last edit
                assert p.wait_for(lambda pb: pb.gui[pb.gui_uuid("frame")].value == final, 10)
        assert app.errors == []
    finally:
        for p in probes:
            p.close()


# --- the six cameras ------------------------------------------------------------------------------------
CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")  # nuScenes' order


def test_six_camera_frustums_are_drawn(app, probe):
    set_toggles(app, {"camera"})
    settle(app, probe)
    assert set(visible(probe)) == {"/" + ch.lower() for ch in CHANNELS}
    set_toggles(app, set())
    settle(app, probe)
    assert not visible(probe)


def test_panel_camera_selector_switches_the_overlay_panel_between_the_six_cameras(app, probe, small_dataset):
    # Oracle: each camera's JPEG decoded here and scaled to the panel's width; the overlay leaves the
    # pixels where nothing is drawn as they are, so the panel is nearest to its own camera's picture.
    app.show_frame(0)
    frame = app.ds.frame(app.tokens[0], index=0)
    originals = {}
    for ch in CHANNELS:
        bgr = cv2.imread(str(small_dataset / frame.cameras[ch].path))
        originals[ch] = cv2.resize(bgr[:, :, ::-1], (640, 360), interpolation=cv2.INTER_AREA).astype(np.int16)
    assert tuple(app.panel_camera.options) == CHANNELS
    probe.set_gui_value("camera image", "overlay/pred")
    shown = {}
    for ch in (*CHANNELS[1:], CHANNELS[0]):
        probe.set_gui_value("panel camera", ch)  # as the page sends it
        assert probe.wait_for(lambda pb: app.panel_camera.value == ch and app.camera_image.value == "overlay/pred", 20)
        # the value lands before its callback has scheduled the redraw: wait, then draw the newest state
        assert app.wait_idle(60)
        app.refresh()
        panel = np.asarray(app.camera_panel.image, np.int16)
        diffs = {c: float(np.abs(panel - o).mean()) for c, o in originals.items()}
        assert min(diffs, key=diffs.get) == ch, diffs
        shown[ch] = panel
    # the front camera sees the model's voxels: the overlay is drawn over it, not the bare image
    assert (np.abs(shown["CAM_FRONT"] - originals["CAM_FRONT"]).max(axis=2) > 40).mean() > 0.01
    probe.set_gui_value("camera image", "camera")
    assert probe.wait_for(lambda pb: app.camera_image.value == "camera", 20) and app.wait_idle(60)
    app.refresh()
    assert np.abs(np.asarray(app.camera_panel.image, np.int16) - originals["CAM_FRONT"]).max() <= 1  # the plain image
    assert app.errors == []


# --- panels, playback ----------------------------------------------------------------------------------------
def test_iou_panel_shows_the_frame_metrics_and_the_scored_frames(app):
    app.show_frame(1)
    m = app.frame(1).metrics
    assert f"| mIoU | {100 * m['miou']:.1f} |" in app.iou_table.content
    x = list(app.iou_plot.data[0])
    assert x == [float(i) for i in app.cached()]
    i = x.index(1.0)
    assert app.iou_plot.data[1][i] == pytest.approx(100 * np.nan_to_num(m["miou"]))


def test_iou_panel_shows_where_the_missed_voxels_were_lost(app):
    app.show_frame(1)
    v = app.frame(1).layers.voxels
    missed = len(v["errors/fn"]) + len(v["errors/wrong_class"])  # FN + wrong class, from the error sets
    content = app.iou_table.content
    assert "Where this frame's missed voxels were lost" in content
    assert f"| **all** | **{missed}** |" in content
    assert "scored frames" in content.split("Where this frame's")[1]


def test_score_every_frame_fills_the_plot(app, probe):
    probe.set_gui_value("score every frame", True)  # a click
    assert probe.wait_for(lambda pb: any(g.type == "GuiProgressBarMessage" and g.value == 100.0 for g in pb.gui.values()), 120)
    assert app.wait_idle(60)
    assert list(app.iou_plot.data[0]) == [float(i) for i in app.indices]
    assert app.errors == []


def test_play_advances_frames_until_paused(app, probe):
    app.show_frame(0)
    app.speed.value = 10.0
    play = probe.gui_uuid("Play")
    probe.set_gui_value(play, True)  # a click
    assert probe.wait_for(lambda pb: pb.gui[pb.gui_uuid("frame")].value not in (0, 0.0), 30)
    assert probe.wait_for(lambda pb: pb.gui[play].label == "Pause", 10)
    probe.set_gui_value(play, True)
    assert probe.wait_for(lambda pb: pb.gui[play].label == "Play", 10)
    assert app.wait_idle(30)
    stopped_at = app.current_index()
    threading.Event().wait(1.0)
    assert app.current_index() == stopped_at


# --- the command line ---------------------------------------------------------------------------------------
def test_scene_command_serves_viser_and_stops_on_ctrl_c(small_dataset):
    proc, port = start_serving("scene", "--backend", "viser", "--dataroot", small_dataset, "--no-model", "--frames", 2, "--port", 0)
    try:
        with ViserProbe("127.0.0.1", port) as probe:
            # without a model: camera, LiDAR and ground truth, over the two keyframes asked for
            assert probe.wait_for(lambda pb: {"/cam_front", "/lidar", "/occ/gt"} <= {k for k, v in pb.nodes.items() if v.visible}, 120)
            assert probe.gui[probe.gui_uuid("frame")].props["max"] == 1
    finally:
        assert stop(proc) == 0


def test_scene_command_rejects_rerun_options_for_viser(small_dataset, tmp_path):
    r = run_cli("occviz", "scene", "--backend", "viser", "--dataroot", small_dataset, "--no-model", "--save", tmp_path / "x.rrd")
    assert r.returncode == 2 and "Rerun options" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    refused_choice(run_cli("occviz", "scene", "--backend", "vizer", "--dataroot", small_dataset, "--no-model"),
                   "--backend", "vizer", "rerun", "viser")


# --- RayIoU ----------------------------------------------------------------------------------------------
def test_ray_checkboxes_are_the_ray_layers_and_show_their_point_clouds(app, probe):
    from occviz.layers.rays import RAY_COLORS

    assert [x for x in app.toggles if x.startswith("rays/")] == list(names.RAY_LAYERS)
    assert {names.ray(o) for o in RAY_COLORS} == set(names.RAY_LAYERS)  # every outcome has its colour
    app.show_frame(0)
    pts = app.frame(0).layers.points
    assert set(pts) == set(names.RAY_LAYERS) and sum(len(p.positions) for p in pts.values()) > 0
    drawn = [x for x in names.RAY_LAYERS if len(pts[x].positions)]
    for layer in drawn:
        o = layer.split("/", 1)[1]
        assert (pts[layer].colors == RAY_COLORS[o]).all()
        set_toggles(app, {layer})
        settle(app, probe)
        assert visible(probe) == {node_name(layer): None}
        assert probe.snapshot()[node_name(layer)].type == "PointCloudMessage"
        probe.set_gui_value(layer_label(layer), False)  # as the page sends it
        assert probe.wait_for(lambda pb: not pb.nodes.get(node_name(layer)) or not pb.nodes[node_name(layer)].visible, 30), layer
    assert app.errors == []


def rays_oracle(ds, app, indices):
    """Each frame's RayIoU counts cast here from its drawn prediction against the cached GT rays."""
    from occmodel.eval import ray_cache
    from occmodel.eval.rayiou import RayIoU, dataset_origins, score_prediction

    frames, scene = {}, RayIoU()
    for i in indices:
        tok = app.tokens[i]
        pred = app.frame(i).layers.voxels["pred"]
        dense = np.full((200, 200, 16), FREE, np.uint8)
        dense[tuple(pred.indices.T)] = pred.labels
        counts = score_prediction(dense, *ray_cache.gt_rays(ds, tok), dataset_origins(ds, tok))
        one = RayIoU()
        one.add_counts(*counts)
        frames[i] = one.result()
        scene.add_counts(*counts)
    return frames, scene.result()


def test_iou_panel_shows_the_frames_and_the_scored_frames_rayiou(app, ds):
    for i in app.indices:
        app.frame(i)  # every frame scored: the scene column sums them all
    app.show_frame(1)
    frames, scene = rays_oracle(ds, app, app.cached())

    def pct(v):
        return "—" if v is None else f"{100 * v:.1f}"

    content = app.iou_table.content
    assert f"| RayIoU | {pct(frames[1]['mean'])} | {pct(scene['mean'])} |" in content, content
    for t in ("1", "2", "4"):
        assert f"| RayIoU@{t} | {pct(frames[1]['at'][t])} | {pct(scene['at'][t])} |" in content, content

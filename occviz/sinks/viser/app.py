"""The Viser inspection app: one scene, frame by frame, every layer, in a browser.

Threads: Viser calls GUI callbacks on its own threads; each callback only records that the view is
out of date (``_schedule``). One render thread brings the scene up to date with the newest GUI state,
so 200 slider moves cost one redraw per moment the renderer is free, not 200 queued redraws; a
playback thread advances the frame slider while playing. ``show_frame``/``refresh`` render
synchronously for tests and benchmarks.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from typing import Callable, Iterable, Iterator

import numpy as np
import viser

from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.data.keyframes import scene_items
from occmodel.data.frame import FRONT
from occmodel.runtime.errors import DataError
from occmodel.eval.metrics import metrics_from_confusion
from occviz.layers import names as vocab
from occviz.layers.frame import model_keys, source_list
from occviz.layers.names import (CAMERA_IMAGES, COMPARE_SETS, DATA_LAYERS, ERROR_SETS, is_fn_stage, is_level, is_model_layer,
                                 is_masked, layer_label, layer_names, layer_predicate, prefixed)
from occviz.layers.summary import RAYIOU_ROWS, rayiou_value, scene_attribution, scene_rayiou
from occviz.sinks.viser.frames import ALL_CLASSES, CLASS_CHOICES, MASK_MODES, ViewFrame, build_view_frame, select
from occviz.sinks.viser.scene import (LayerNodes, add_arrows, add_boxes, add_camera, add_lidar, add_points, add_voxels, camera_node,
                                      node_name)

__all__ = ["ViserApp", "layer_label", "layer_names"]
METRIC_LABELS = {"miou": "mIoU", "iou": "IoU", "precision": "precision", "recall": "recall"}


def _pct(v: float) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{100 * v:.1f}"


class ViserApp:
    """``ViserApp(ds, scene, predictor, describe=...).serve()`` -> URL; ``show_frame(i)``; ``stop()``
    (``occviz.pipeline.show.viser_app`` builds one with the frame pipeline).

    ``ds``: an ``occmodel.data.nuscenes.NuScenes`` (the scene's keyframe list); ``scene``: token or name;
    frames ``start``..``stop`` (exclusive) of the scene; ``predictor``: a prediction source
    (``occmodel.predictions.sources``), a Predictor, a list of two sources (a comparison: a model selector
    and the compare/* layers), or None (data only). ``describe(indices)`` yields, for keyframes of the
    scene in order, (index, FrameLayers, the frame's OccupancyGT or None, seconds {load, describe}):
    one index when the slider asks, all the unscored ones for the IoU plot.
    """

    def __init__(self, ds, scene: str, predictor=None, *, describe: Callable[[list[int]], Iterator[tuple]], start: int = 0,
                 stop: int | None = None, host: str = "127.0.0.1", port: int = 8080, show: Iterable[str] | None = None,
                 mask_mode: str = "all", find: str = "", initial: int | None = None, audit: Iterable[str] = ()):
        self.ds = ds
        self.scene = ds.scene(scene)
        self.tokens = [it.sample_token for it in scene_items(ds, self.scene.token)]
        stop = len(self.tokens) if stop is None else min(stop, len(self.tokens))
        if not 0 <= start < stop:
            raise DataError(f"{self.scene.name} has {len(self.tokens)} keyframes; no frames in {start}..{stop - 1}")
        self.indices = list(range(start, stop))
        self.sources = source_list(predictor)
        self.predictor = self.sources[0] if self.sources else None
        self.model_keys = model_keys(self.sources)
        self.describe = describe
        self.host, self.port = host, port
        first = self.predictor
        self.layers = layer_names(first.decoder_depth if first is not None else None, has_input=first is not None and first.kind == "model",
                                  compare=len(self.sources) == 2)
        self.layers += list(audit)  # the label audit's layers (audit/<check>), shown when the page opens: asked for
        if mask_mode not in MASK_MODES:
            raise ValueError(f"unknown mask mode {mask_mode!r}; expected one of: {', '.join(MASK_MODES)}")
        # Layers ticked when the page opens (names or the groups "errors", "levels"; None = a default set).
        default = ({vocab.CAMERA, vocab.PRED, vocab.BOXES} if predictor is not None
                   else {vocab.CAMERA, vocab.GT, vocab.LIDAR_POINTS, vocab.BOXES})
        keep = layer_predicate(show) if show is not None else default.__contains__
        self.initially_shown = {layer for layer in self.layers if keep is None or keep(layer) or vocab.is_audit(layer)}
        self.initial_mask_mode = mask_mode
        self.initial_find = find or ""  # a query for the find box (occviz.sinks.viser.find), answered when the page opens
        self.initial_frame = initial if initial in self.indices else self.indices[0]
        self.server: viser.ViserServer | None = None
        self.errors: list[str] = []  # exceptions raised while rendering (the GUI threads must not die)
        self.last_draw_s = float("nan")  # time of the last redraw, scene messages queued (inference excluded)
        self._cache: dict[int, ViewFrame] = {}
        self._cache_lock = threading.RLock()
        self._frame_locks: dict[int, threading.Lock] = {}
        self._render_lock = threading.RLock()
        self._cond = threading.Condition()
        self._dirty = False
        self._busy = False
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._panel_key = None
        self._camera_panel_key = None
        self.channels: list[str] = []  # the cameras of the first frame, in nuScenes' order

    # --- frames: inference once per frame, cached while the page is open ---------------------
    def frame(self, i: int) -> ViewFrame:
        """Frame ``i`` described (inference included) on first use, then from the cache."""
        with self._cache_lock:
            if i in self._cache:
                return self._cache[i]
            lock = self._frame_locks.setdefault(i, threading.Lock())
        # Computed under the frame's own lock: two threads never run the model on one frame, and the
        # panels (which read the cache) do not wait for inference of another frame.
        with lock:
            with self._cache_lock:
                if i in self._cache:
                    return self._cache[i]
            (_, layers, gt, seconds), = self.describe([i])  # a folder without this frame: said on the page
            return self._keep(i, layers, gt, seconds)

    def _keep(self, i: int, layers, gt, seconds) -> ViewFrame:
        vf = build_view_frame(layers, gt, seconds)
        with self._cache_lock:
            return self._cache.setdefault(i, vf)

    def cached(self) -> list[int]:
        with self._cache_lock:
            return sorted(self._cache)

    # --- lifecycle ------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.server.get_port() if self.server else self.port}"

    def serve(self) -> str:
        """Start the server (binding ``host``:``port``; port 0 = any free one), build the page, draw the
        first frame; returns the URL. Returns at once: the server runs on background threads."""
        self.server = viser.ViserServer(host=self.host, port=self.port, label=f"occviz · {self.scene.name}", verbose=False)
        if self.port and self.server.get_port() != self.port:  # viser moves on to the next free port by itself
            print(f"occviz viser: port {self.port} is in use; serving on {self.server.get_port()}", file=sys.stderr)
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        # high above and behind the ego: the whole grid the six cameras cover is in view
        cam.position, cam.look_at, cam.up = (-30.0, 0.0, 40.0), (4.0, 0.0, 0.0), (0.0, 0.0, 1.0)
        self.server.scene.world_axes.visible = False
        self.nodes = LayerNodes(self.server.scene)
        self.channels = list(self.frame(self.indices[0]).layers.cameras)
        self._build_gui()
        self.frame_slider.value = self.initial_frame
        self.refresh()
        for target, name in ((self._render_loop, "occviz-render"), (self._play_loop, "occviz-play")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self.url

    def stop(self) -> None:
        self._stopping.set()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout=10)
        self._threads.clear()
        if self.server is not None:
            self.server.stop()
            self.server = None

    # --- GUI: each control next to the state it changes -----------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        lo, hi = self.indices[0], self.indices[-1]
        with gui.add_folder("Frame"):
            # A one-frame range still needs min < max for the slider; the extra value is clamped.
            self.frame_slider = gui.add_slider("frame", min=lo, max=max(hi, lo + 1), step=1, initial_value=lo,
                                               disabled=hi == lo)
            self.frame_slider.on_update(lambda _: self._schedule())
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.speed = gui.add_slider("speed (frames/s)", min=0.5, max=10.0, step=0.5, initial_value=2.0)
            self.playing = False

            @self.play_button.on_click
            def _(_) -> None:
                self.playing = not self.playing
                self.play_button.label = "Pause" if self.playing else "Play"
                self.play_button.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

            self.info = gui.add_markdown("")

        self.toggles: dict[str, viser.GuiCheckboxHandle] = {}

        def checkbox(layer: str) -> None:
            box = gui.add_checkbox(layer_label(layer), initial_value=layer in self.initially_shown)
            box.on_update(lambda _: self._schedule())
            self.toggles[layer] = box

        with gui.add_folder("Layers"):
            for layer in (*DATA_LAYERS, vocab.INPUT, vocab.PRED):
                if layer in self.layers:
                    checkbox(layer)
            self.camera_image = gui.add_dropdown("camera image", [c for c in CAMERA_IMAGES if c == vocab.CAMERA or self.predictor is not None],
                                                 hint="what every camera frustum and the camera panel show: the image, or the prediction / errors over it")
            self.camera_image.on_update(lambda _: self._schedule())
            self.model_choice = None
            if len(self.sources) > 1:
                # which model drives prediction, errors, overlays, BEV and the IoU panel
                self.model_choice = gui.add_dropdown("model", [s.name for s in self.sources], initial_value=self.sources[0].name,
                                                     hint="the model whose prediction, errors, BEV and IoU are shown")
                self.model_choice.on_update(lambda _: self._model_changed())
            if self.predictor is not None:
                with gui.add_folder("Errors"):
                    for e in ERROR_SETS:
                        checkbox(vocab.error(e))
                with gui.add_folder("Flow", expand_by_default=False):
                    for layer in (vocab.FLOW_PRED, vocab.FLOW_ERROR):
                        checkbox(layer)
                with gui.add_folder("Rays (RayIoU, first model)", expand_by_default=False):
                    # where each ray from the keyframe's own LiDAR hit the ground truth, by its outcome at 2 m
                    for layer in self.layers:
                        if layer in vocab.RAY_LAYERS:
                            checkbox(layer)
                with gui.add_folder("Why missed", expand_by_default=False):
                    for layer in self.layers:
                        if is_fn_stage(layer):
                            checkbox(layer)
                if len(self.sources) == 2:
                    names = [s.name for s in self.sources]
                    with gui.add_folder(f"Compare A = {names[0]}, B = {names[1]}"):
                        for c in COMPARE_SETS:
                            checkbox(vocab.compare(c))
                with gui.add_folder("Decoder levels", expand_by_default=False):
                    for layer in self.layers:
                        if is_level(layer):
                            checkbox(layer)

        from occviz.sinks.viser.find import FindPanel

        self.find = FindPanel(self, self.initial_find)
        if any(vocab.is_audit(layer) for layer in self.layers):
            with gui.add_folder("Label audit"):  # the ground truth checked against the sensors (docs/audit.md)
                for layer in self.layers:
                    if vocab.is_audit(layer):
                        checkbox(layer)

        with gui.add_folder("Camera panel"):
            # which camera the panel shows large, with the overlay "camera image" picks
            self.panel_camera = gui.add_dropdown("panel camera", self.channels, initial_value=FRONT if FRONT in self.channels else self.channels[0],
                                                 hint="the camera whose image (with the prediction or errors, as 'camera image' says) the panel shows")
            self.panel_camera.on_update(lambda _: self._schedule())
            self.camera_panel = gui.add_image(np.zeros((9, 16, 3), np.uint8), label="camera panel", format="jpeg", jpeg_quality=85)

        with gui.add_folder("Filters"):
            self.class_filter = gui.add_dropdown("classes", CLASS_CHOICES, initial_value=ALL_CLASSES,
                                                 hint="labelled layers: GT, masks, prediction, errors (GT or predicted class)")
            self.class_filter.on_update(lambda _: self._schedule())
            self.mask_mode = gui.add_dropdown("mask mode", MASK_MODES, initial_value=self.initial_mask_mode,
                                              hint="keep prediction, GT and errors inside the camera- or LiDAR-visible mask")
            self.mask_mode.on_update(lambda _: self._schedule())

        if self.predictor is not None:
            with gui.add_folder("IoU"):
                self.iou_plot = gui.add_uplot(
                    (np.zeros(1), np.zeros(1), np.zeros(1)),
                    series=({"label": "frame"}, {"label": "mIoU %", "stroke": "#e8590c", "width": 2},
                            {"label": "IoU %", "stroke": "#1c7ed6", "width": 2}),
                    title="per frame (scored so far)", scales={"x": {"time": False}, "y": {"range": (0, 100)}},
                    aspect=1.6, visible=False,
                )
                self.score_button = gui.add_button("score every frame", hint="run the model on every frame of the range now")
                self.score_progress = gui.add_progress_bar(0.0, visible=False)

                @self.score_button.on_click
                def _(_) -> None:
                    self.score_button.disabled = True
                    t = threading.Thread(target=self._score_all, name="occviz-score", daemon=True)
                    t.start()

                self.iou_table = gui.add_markdown("")
            with gui.add_folder("Bird's-eye view", expand_by_default=False):
                blank = np.zeros((8, 8, 3), np.uint8)
                self.bev = {vocab.bev(vocab.PRED): gui.add_image(blank, label="BEV prediction"), vocab.bev(vocab.GT): gui.add_image(blank, label="BEV ground truth"),
                            vocab.bev("flow"): gui.add_image(blank, label="BEV flow (ground truth)")}

    # --- the model selector ---------------------------------------------------------------------------
    def model_index(self) -> int:
        if self.model_choice is None:
            return 0
        return [s.name for s in self.sources].index(self.model_choice.value)

    def key(self, layer: str) -> str:
        """The FrameLayers name of ``layer`` for the selected model (``pred`` -> ``models/b/pred``)."""
        return prefixed(layer, self.model_keys[self.model_index()]) if is_model_layer(layer) else layer

    def metrics_of(self, vf: ViewFrame) -> dict | None:
        ms = vf.layers.metrics
        k = self.model_index()
        return ms[k] if k < len(ms) else vf.metrics

    def _model_changed(self) -> None:
        self._panel_key = None
        self._schedule()

    # --- rendering --------------------------------------------------------------------------------
    def _schedule(self) -> None:
        with self._cond:
            self._dirty = True
            self._cond.notify_all()

    def current_index(self) -> int:
        return int(min(max(int(round(self.frame_slider.value)), self.indices[0]), self.indices[-1]))

    def show_frame(self, i: int) -> float:
        """Show keyframe ``i`` now (as if the slider moved there); returns the seconds it took."""
        if i not in self.indices:
            raise IndexError(f"frame {i} is outside the app's range {self.indices[0]}..{self.indices[-1]}")
        self.frame_slider.value = i
        return self.refresh()

    def refresh(self) -> float:
        """Bring the scene up to date with the GUI state now; returns the seconds it took."""
        t0 = time.perf_counter()
        with self._render_lock:
            self._render()
        return time.perf_counter() - t0

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Wait until every scheduled redraw has been done."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._dirty or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        with self._render_lock:  # a synchronous refresh() may still be drawing
            return True

    def _render_loop(self) -> None:
        while not self._stopping.is_set():
            with self._cond:
                while not self._dirty and not self._stopping.is_set():
                    self._cond.wait()
                if self._stopping.is_set():
                    return
                self._dirty = False
                self._busy = True
            try:
                with self._render_lock:
                    self._render()
            except Exception:  # keep serving; the page shows what is wrong
                msg = traceback.format_exc(limit=4)
                self.errors.append(msg)
                print(f"occviz viser: redraw failed:\n{msg}", file=sys.stderr)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _render(self) -> None:
        i = self.current_index()
        vf = self.frame(i)  # may run the model (seconds)
        if self._dirty and self.current_index() != i:
            return  # the slider moved on while inferring: draw the newest frame instead
        t0 = time.perf_counter()
        mode, cls, image = self.mask_mode.value, self.class_filter.value, self.camera_image.value
        with self.server.atomic():  # clients apply the whole frame change at once
            for layer in self.layers:
                self._sync_layer(layer, i, vf, mode, cls, image)
        self.last_draw_s = time.perf_counter() - t0
        self._sync_camera_panel(i, vf, image)
        self._update_panels(i, vf)

    def _sync_layer(self, layer: str, i: int, vf: ViewFrame, mode: str, cls: str, image: str) -> None:
        L = vf.layers
        on = self.toggles[layer].value
        if layer == vocab.CAMERA:  # one frustum per camera, all under the one checkbox
            wanted = self.key(image) if image != vocab.CAMERA else None
            boxes = self.toggles[vocab.BOXES].value  # the boxes layer brings their wireframes on the images
            for ch in dict.fromkeys([*self.channels, *L.cameras]):
                if ch not in L.cameras:
                    self.nodes.drop(camera_node(ch))  # a frame without this camera
                    continue
                self._show(camera_node(ch), on, i, (i, wanted, boxes),
                           lambda scene, name, ch=ch: add_camera(scene, name, L.cameras[ch], vf.camera_image(ch, wanted, boxes)))
            return
        if layer == vocab.LIDAR_POINTS:
            key, draw = (i,), lambda scene, name: add_lidar(scene, name, L)
        elif layer == vocab.BOXES:
            if L.boxes is None:
                self.nodes.drop(layer)  # a frame without boxes
                return
            key, draw = (i,), lambda scene, name: add_boxes(scene, name, L.boxes)
        elif layer in vocab.FLOW_ARROWS:
            arrows = L.arrows.get(self.key(layer))
            if arrows is None:
                self.nodes.drop(layer)  # no flow in the ground truth / this source's prediction
                return
            key, draw = (i, self.key(layer)), lambda scene, name: add_arrows(scene, name, arrows) if len(arrows) else None
        elif layer in vocab.RAY_LAYERS:  # points, not voxels: no mask or class filter applies
            pts = L.points.get(layer)
            if pts is None:
                self.nodes.drop(layer)  # a frame without ground truth, or scored without rays
                return
            key, draw = (i,), lambda scene, name: add_points(scene, name, pts) if len(pts.positions) else None
        elif self.key(layer) not in L.voxels:
            self.nodes.drop(layer)  # e.g. errors of a frame without ground truth
            return
        else:
            src = self.key(layer)
            labelled = src in vf.classes
            key = (i, src, mode if is_masked(src) else None, cls if labelled else None)

            def draw(scene, name, src=src):
                v = select(vf, src, mode, cls)
                return add_voxels(scene, name, v) if len(v) else None

        self._show(layer, on, i, key, draw)

    def _show(self, node: str, on: bool, i: int, key, draw) -> None:
        if on:
            self.nodes.show(node, key, draw)
        else:
            self.nodes.hide(node, i)

    def layer_nodes(self, layer: str, vf: ViewFrame) -> list[str]:
        """The scene nodes that ``layer`` draws for a frame (the "camera" layer: one per camera)."""
        if layer == vocab.CAMERA:
            return [node_name(camera_node(ch)) for ch in vf.layers.cameras]
        return [node_name(layer)]

    def _sync_camera_panel(self, i: int, vf: ViewFrame, image: str) -> None:
        """The panel camera's image, with the overlay "camera image" picks (for the selected model)."""
        ch = self.panel_camera.value
        wanted = self.key(image) if image != vocab.CAMERA else None
        boxes = self.toggles[vocab.BOXES].value
        key = (i, ch, wanted, boxes)
        if key == self._camera_panel_key:
            return
        img = vf.camera_image(ch, wanted, boxes)
        self.camera_panel.image = img if img is not None else np.zeros((9, 16, 3), np.uint8)  # None: this frame lacks that camera
        self._camera_panel_key = key

    # --- panels -------------------------------------------------------------------------------------
    def _update_panels(self, i: int, vf: ViewFrame) -> None:
        key = (i, len(self.cached()), self.model_index())
        if key == self._panel_key:
            return
        self._panel_key = key
        L = vf.layers
        lines = [f"**{L.scene_name}** · keyframe {i} of {self.indices[0]}..{self.indices[-1]}{' · night' if L.night else ''}",
                 f"`{L.sample_token}`", ""]
        counts = ", ".join(f"{k} {len(v)}" for k, v in L.voxels.items() if k in (vocab.GT, vocab.PRED))
        lines.append(f"voxels: {counts or 'none'}; load {vf.seconds['load']:.2f} s, describe {vf.seconds['describe']:.2f} s")
        if L.dropped_points:
            lines.append(f"{L.dropped_points} non-finite LiDAR points dropped by the reader")
        if not vf.has_masks:
            lines.append("no Occ3D ground truth for this frame: mask modes do not filter it")
        self.info.content = "\n\n".join(lines)
        if self.predictor is None:
            return
        self._update_iou(vf)
        for name, handle in self.bev.items():
            if self.key(name) in L.images:
                handle.image = L.images[self.key(name)]

    def _scored(self) -> list[tuple[int, dict]]:
        with self._cache_lock:
            scored = [(i, self.metrics_of(vf)) for i, vf in sorted(self._cache.items())]
        return [(i, m) for i, m in scored if m is not None]

    def _update_iou(self, vf: ViewFrame) -> None:
        scored = self._scored()
        if scored:
            x = np.array([i for i, _ in scored], np.float64)
            y = [np.array([100 * np.nan_to_num(m[k], nan=0.0) for _, m in scored]) for k in ("miou", "iou")]
            self.iou_plot.data = (x, *y)
            self.iou_plot.visible = True
        m = self.metrics_of(vf)
        if m is None:
            self.iou_table.content = "No ground truth for this frame: nothing to score."
            return
        scene = metrics_from_confusion(sum(s["confusion"] for _, s in scored))
        # RayIoU of the scored frames: their ray counts summed (as the metric is defined), not a mean
        ray_scene = scene_rayiou([(i, "", s) for i, s in scored]) if m.get("rayiou") is not None else None
        rays = [] if ray_scene is None else [f"| {label} | {_pct(rayiou_value(m['rayiou'], t))} | {_pct(rayiou_value(ray_scene, t))} |"
                                             for label, t in RAYIOU_ROWS]
        lines = [
            f"| | frame | {len(scored)} scored frames |", "|---|---|---|",
            *(f"| {label} | {_pct(m[k])} | {_pct(scene[k])} |" for k, label in METRIC_LABELS.items()), *rays,
            "", "| class | frame IoU % | scored frames IoU % |", "|---|---|---|",
            *(f"| {CLASS_NAMES[c]} | {_pct(m['class_iou'][c])} | {_pct(scene['class_iou'][c])} |" for c in range(NUM_SEMANTIC)),
        ]
        # where the missed voxels were lost: this frame, then the scored frames together
        if m.get("attribution") is not None:
            lines += ["", m["attribution"].markdown("#### Where this frame's missed voxels were lost")]
            lines += ["", scene_attribution([(i, "", s) for i, s in scored]).markdown(
                f"#### Where the missed voxels were lost, {len(scored)} scored frames")]
        self.iou_table.content = "\n".join(lines)

    def _score_all(self) -> None:
        try:
            self.score_progress.visible = True
            todo = [i for i in self.indices if i not in self.cached()]
            done = len(self.indices) - len(todo)
            for n, (i, layers, gt, seconds) in enumerate(self.describe(todo), done + 1):
                if self._stopping.is_set():
                    return
                self._keep(i, layers, gt, seconds)
                self.score_progress.value = 100.0 * n / len(self.indices)
                self._panel_key = None
                self._schedule()  # the plot and the scene columns now include frame i
            self.score_progress.value = 100.0  # every frame scored (some were, before the click)
            self._panel_key = None
            self._schedule()
        except Exception:
            self.errors.append(traceback.format_exc(limit=4))
        finally:
            if self.server is not None:
                self.score_button.disabled = False

    # --- playback -------------------------------------------------------------------------------------
    def _play_loop(self) -> None:
        while not self._stopping.wait(1.0 / max(float(self.speed.value), 0.1)):
            if not self.playing:
                continue
            with self._cond:
                busy = self._dirty or self._busy
            if busy:
                continue  # wait for the frame on screen before moving on (inference may be slower than playback)
            i = self.current_index()
            self.frame_slider.value = self.indices[0] if i >= self.indices[-1] else i + 1

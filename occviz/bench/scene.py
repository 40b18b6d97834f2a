"""Benchmark of the viewer on one scene with the model: the .rrd export (time split, size) and the Viser
app's frame-switch latency, as a server and as a connected client see it."""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

from occmodel.eval.regions import DEFAULT_REGION
from occviz.layers import names

BUDGET_S, BUDGET_FRAMES = 60.0, 20  # the target: a 20-frame scene with inference and all layers to .rrd on 2 cores


class TimedPredictor:
    """The predictor, with the time spent in ``predict`` added up (to split model time from the
    time spent turning its output into layers)."""

    def __init__(self, predictor):
        self.predictor, self.seconds, self.calls = predictor, 0.0, 0
        self.decoder_depth = predictor.decoder_depth
        # the same kind of source as the one timed (occmodel.predictions.sources), so the same layers are drawn
        for attr, default in (("kind", "model"), ("name", "model"), ("needs_image", True), ("description", "the model")):
            setattr(self, attr, getattr(predictor, attr, default))

    def predict(self, frame):
        t0 = time.perf_counter()
        try:
            return self.predictor.predict(frame)
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1


def load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def bench_export(ds, scene: str, predictor, frames: int, out: Path | None = None) -> dict:
    """Record ``frames`` keyframes with every layer to an .rrd; wall time, split, size per frame."""
    from occviz.pipeline.recordings import record_to_file

    timed = TimedPredictor(predictor)
    load_before = load_average()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(out) if out is not None else Path(tmp) / "bench.rrd"
        t0 = time.perf_counter()
        stats = record_to_file(ds, ds.scene(scene).token, path, 0, frames, timed)
        wall = time.perf_counter() - t0
        size = os.path.getsize(path)
    n = max(stats.frames, 1)
    seconds = dict(stats.seconds)
    seconds["model"] = timed.seconds
    seconds["layers"] = seconds["infer"] - timed.seconds  # errors, BEV, overlays, metrics, voxel sets
    return {"frames": stats.frames, "wall_s": wall, "seconds": seconds, "bytes_per_frame": size / n,
            "within_budget": wall / n <= BUDGET_S / BUDGET_FRAMES, "load_average": (load_before, load_average())}


def bench_attribution_cost(ds, scene: str, predictor, frames: int, rounds: int = 2) -> dict:
    """The cost of the "why missed" attribution on ``occviz scene --save``: the export of
    ``bench_export`` with it off and on, alternating ``rounds`` times in this run (so both see the same
    machine load and warm caches), medians of each."""
    from occviz.layers.attribution import attribution_enabled

    runs: dict[str, list[dict]] = {"off": [], "on": []}
    traced_s = []  # time inside the attribution itself: less sensitive to machine load than wall differences
    for _ in range(rounds):
        for setting in ("off", "on"):
            with attribution_enabled(setting == "on") as switch:
                runs[setting].append(bench_export(ds, scene, predictor, frames))
            if switch.on:
                traced_s.append(switch.seconds)
    med = {k: {"wall_s": statistics.median(r["wall_s"] for r in v),
               "layers_s": statistics.median(r["seconds"]["layers"] for r in v),
               "log_s": statistics.median(r["seconds"]["log"] for r in v),
               "bytes_per_frame": statistics.median(r["bytes_per_frame"] for r in v)} for k, v in runs.items()}
    return {"frames": runs["on"][0]["frames"], "rounds": rounds, **med,
            "overhead": med["on"]["wall_s"] / med["off"]["wall_s"] - 1.0,
            "attribution_s": statistics.median(traced_s),
            "walls": {k: [r["wall_s"] for r in v] for k, v in runs.items()}}


def format_attribution_cost(cost: dict, budget: float = 0.20) -> str:
    off, on = cost["off"], cost["on"]
    ok = cost["overhead"] <= budget
    return "\n".join([
        f"| attribution cost ({cost['frames']} keyframes, medians of {cost['rounds']} alternating runs) | off | on |",
        "|---|---|---|",
        f"| wall time | {off['wall_s']:.2f} s | {on['wall_s']:.2f} s |",
        f"| layers from the prediction | {off['layers_s']:.2f} s | {on['layers_s']:.2f} s |",
        f"| logging to Rerun | {off['log_s']:.2f} s | {on['log_s']:.2f} s |",
        f"| .rrd size per frame | {off['bytes_per_frame'] / 1e6:.2f} MB | {on['bytes_per_frame'] / 1e6:.2f} MB |",
        f"| of which the attribution itself (stage_layers) | | {cost['attribution_s']:.2f} s "
        f"({100 * cost['attribution_s'] / off['wall_s']:.1f} % of the wall time off) |",
        f"| overhead of attribution | | {100 * cost['overhead']:+.1f} % (budget {100 * budget:.0f} %: {'met' if ok else 'NOT met'}) |",
        "", "wall times per run (off / on): " + " / ".join(
            f"{', '.join(f'{w:.2f}' for w in cost['walls'][k])} s" for k in ("off", "on")),
    ])


def _client_latency(app, probe, i: int) -> tuple[float, float]:
    """Switch to frame ``i``; (server seconds until every scene message is queued, seconds until the
    client has received the last node the frame changes)."""
    from occviz.sinks.viser.frames import select

    t0 = time.perf_counter()
    server_s = app.show_frame(i)
    vf = app.frame(i)
    # voxel layers that are on and non-empty must arrive re-created (their content changes per frame)
    want = [n for k, box in app.toggles.items()
            if box.value and (k in (names.CAMERA, names.LIDAR_POINTS) or (k in vf.layers.voxels and len(select(vf, k, app.mask_mode.value, app.class_filter.value))))
            for n in app.layer_nodes(k, vf)]

    def arrived(pb) -> bool:
        return all(n in pb.nodes and pb.nodes[n].created >= t0 for n in want)

    if not probe.wait_for(arrived, 60):
        raise RuntimeError(f"frame {i} did not reach the client within 60 s")
    last = max(probe.nodes[n].created for n in want)
    return server_s, last - t0


def bench_viser(ds, scene: str, predictor, frames: int = 5, rounds: int = 4) -> dict:
    """Frame switches in the Viser app on ``frames`` keyframes: the first visit (load + inference +
    draw), then switches between cached frames with the default layers and with every layer on."""
    from occviz.pipeline.show import viser_app
    from occviz.sinks.viser.probe import ViserProbe

    app = viser_app(ds, scene, predictor, stop=frames, host="127.0.0.1", port=0, region=DEFAULT_REGION)
    app.serve()
    res: dict = {"frames": len(app.indices)}
    try:
        with ViserProbe("127.0.0.1", app.server.get_port()) as probe:
            probe.wait_for(lambda pb: pb.replayed, 30)
            cold = [_client_latency(app, probe, i)[1] for i in app.indices[1:]]
            res["first_visit_s"] = statistics.median(cold) if cold else float("nan")
            for setting in ("default layers", "all layers"):
                if setting == "all layers":
                    for box in app.toggles.values():
                        box.value = True
                    app.wait_idle(120)
                server, client = [], []
                order = [i for _ in range(rounds) for i in app.indices]
                for i in order:
                    if i == app.current_index():
                        continue  # not a switch: nothing is sent
                    s, c = _client_latency(app, probe, i)
                    server.append(s)
                    client.append(c)
                vf = app.frame(app.indices[0])
                res[setting] = {"server_ms": 1000 * statistics.median(server), "client_ms": 1000 * statistics.median(client),
                                "client_max_ms": 1000 * max(client), "switches": len(client),
                                "voxels": sum(len(v) for k, v in vf.layers.voxels.items() if app.toggles[k].value)}
            res["bytes_received"] = probe.bytes_received
    finally:
        app.stop()
    return res


def format_scene_bench(export: dict, viser: dict | None, what: str) -> str:
    s = export["seconds"]
    lines = [
        f"Scene benchmark: {what}", "",
        "| .rrd export | value |", "|---|---|",
        f"| keyframes | {export['frames']} |",
        f"| wall time | {export['wall_s']:.1f} s, {export['wall_s'] / max(export['frames'], 1):.2f} s per frame "
        f"(budget {BUDGET_S:.0f} s per {BUDGET_FRAMES} frames: {'met' if export['within_budget'] else 'NOT met'}) |",
        f"| load (files) | {s['load']:.1f} s |", f"| model inference (Predictor.predict) | {s['model']:.1f} s |",
        f"| layers from the prediction (errors, BEV, overlays, metrics) | {s['layers']:.1f} s |",
        f"| logging to Rerun | {s['log']:.1f} s |",
        f"| .rrd size per frame | {export['bytes_per_frame'] / 1e6:.2f} MB |",
    ]
    la = export.get("load_average")
    if la and la[0] is not None:
        lines.append(f"| 1-min load average before / after | {la[0]:.2f} / {la[1]:.2f} (on {os.cpu_count()} CPUs) |")
    if viser:
        lines += ["", "| Viser frame switch | server (median) | client (median) | client (max) | voxels drawn |", "|---|---|---|---|---|"]
        lines.append(f"| first visit (load + inference + draw) | | {viser['first_visit_s']:.2f} s | | |")
        for k in ("default layers", "all layers"):
            v = viser[k]
            lines.append(f"| cached frame, {k} | {v['server_ms']:.0f} ms | {v['client_ms']:.0f} ms | {v['client_max_ms']:.0f} ms | {v['voxels']} |")
    return "\n".join(lines)

"""Rerun front end: record a scene to a file, to a spawned native viewer, or to the web viewer."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Optional

from rich.console import Console

err = Console(stderr=True)
out = Console(soft_wrap=True)  # URLs and paths stay whole, copyable


def load_predictor(checkpoint: Optional[Path], device: str):
    """The model the viewer runs on the fly: a checkpoint file or the bundled default. A bad
    checkpoint or a device this machine lacks is bad input (one line from the CLI), not a crash.

    On the CPU the viewer runs torch on one thread (``OCCVIZ_TORCH_THREADS`` overrides): measured
    here, one frame took 0.12-0.2 s on one thread but 10-30 s on two while another process held
    a core (the sparse layers' many small ops spin-wait on each other), and the viewer always
    shares the machine with its own logging and rendering."""
    import torch

    from occmodel.checkpoint import CheckpointError
    from occmodel.data.errors import DataError
    from occmodel.predictor import Predictor

    if device == "cpu":
        threads = os.environ.get("OCCVIZ_TORCH_THREADS", "1")
        if not threads.isdigit() or int(threads) < 1:
            raise DataError(f"OCCVIZ_TORCH_THREADS={threads!r}: expected a whole number >= 1")
        from occmodel.threads import default_threads

        default_threads(int(threads))  # a default: an explicit --threads N stays in force
    try:
        return Predictor(checkpoint, device=device)
    except CheckpointError as e:
        raise DataError(str(e)) from None


def _blueprint(predictor):
    from occviz.sinks.blueprint import default_blueprint

    return default_blueprint(with_model=predictor is not None, n_levels=predictor.decoder_depth if predictor is not None else 0)


def _record(ds, scene_token: str, rec, start: int, stop: Optional[int], predictor=None):
    from rich.progress import Progress

    from occviz.record import record_scene
    from occviz.sinks.rerun_sink import RerunSink

    sink = RerunSink(rec)
    n = len(ds.sample_tokens(scene_token))
    n = (min(stop, n) if stop else n) - start
    with Progress(console=err, transient=True) as bar:
        task = bar.add_task(ds.scene(scene_token).name, total=n)
        stats = record_scene(ds, scene_token, sink, start=start, stop=stop, predictor=predictor,
                             on_frame=lambda i, total: bar.update(task, completed=i))
    sink.close()
    return stats


def record_to_file(ds, scene_token: str, path: Path, start: int = 0, stop: Optional[int] = None, predictor=None):
    from occviz.outputs import atomic_output
    from occviz.sinks.rerun_sink import open_recording

    with atomic_output(path) as tmp:
        rec = open_recording(ds.scene(scene_token).name, save=tmp, blueprint=_blueprint(predictor))
        return _record(ds, scene_token, rec, start, stop, predictor)


def record_to_viewer(ds, scene_token: str, start: int = 0, stop: Optional[int] = None, predictor=None):
    from occviz.sinks.rerun_sink import open_recording, spawn_viewer

    from occviz import children

    rec = open_recording(ds.scene(scene_token).name, viewer_uri=spawn_viewer(), blueprint=_blueprint(predictor))
    stats = _record(ds, scene_token, rec, start, stop, predictor)
    out.print("the viewer is open; close its window (or Ctrl-C) to end")
    with contextlib.suppress(KeyboardInterrupt):
        for proc in children.live():  # the viewer is our child: it ends with us, so we wait for it
            children.wait(proc)
    return stats


def recording_path(ds, rec_scene) -> Path:
    """``recordings/<scene name>.rrd`` in the working directory (the name checked as a file name)."""
    from occviz.outputs import ensure_dir
    from occviz.safe_paths import output_file

    folder = ensure_dir(Path("recordings"), "recordings/ (in the working directory; or use --save FILE)")
    return output_file(folder, rec_scene.name, source=f"{ds.version}/scene.json scene {rec_scene.token}")


def serve_web(ds, rec_scene, start: int, stop: Optional[int], host: str, port: int, predictor=None) -> None:
    """Write the recording under recordings/, then serve it with the web viewer bound to ``host``
    (the SDK's own web server listens on every interface; the rerun CLI lets us bind one)."""
    from occmodel.data.errors import DataError
    from occviz import children, ports
    from occviz.sinks.rerun_sink import rerun_executable

    ports.require_free(host, port, f"--port {port}")  # before the recording is made, not after
    ports.require_free(host, port + 1, f"--port {port} + 1 (Rerun's gRPC port)")
    path = recording_path(ds, rec_scene)
    record_to_file(ds, rec_scene.token, path, start, stop, predictor)
    url = f"http://{host}:{port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{port + 1}%2Fproxy"
    proc = children.spawn([rerun_executable(), "--serve-web", "--bind", host, "--web-viewer-port", str(port), "--port", str(port + 1), str(path)])
    ports.wait_listening(proc, host, [port, port + 1], "rerun --serve-web")
    out.print(f"serving {path} at {url} (Ctrl-C stops)")
    with contextlib.suppress(KeyboardInterrupt):
        code = children.wait(proc)
        if code != 0:
            raise DataError(f"rerun --serve-web stopped with exit code {code}")

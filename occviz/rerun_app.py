"""Rerun front end: record a scene to a file, to a spawned native viewer, or to the web viewer."""

from __future__ import annotations

import contextlib
import os
import subprocess
from pathlib import Path
from typing import Optional

from rich.console import Console

err = Console(stderr=True)
out = Console(soft_wrap=True)  # URLs and paths stay whole, copyable


def load_predictor(checkpoint: Optional[Path], device: str):
    """The model the viewer runs on the fly: a checkpoint file or the bundled default. A bad
    checkpoint is bad input (one line from the CLI), not a crash.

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
        torch.set_num_threads(int(threads))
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

    rec = open_recording(ds.scene(scene_token).name, viewer_uri=spawn_viewer(), blueprint=_blueprint(predictor))
    return _record(ds, scene_token, rec, start, stop, predictor)


def serve_web(ds, rec_scene, start: int, stop: Optional[int], host: str, port: int, predictor=None) -> None:
    """Write the recording under recordings/, then serve it with the web viewer bound to ``host``
    (the SDK's own web server listens on every interface; the rerun CLI lets us bind one)."""
    from occviz.sinks.rerun_sink import rerun_executable

    path = Path("recordings") / f"{rec_scene.name}.rrd"
    path.parent.mkdir(exist_ok=True)
    record_to_file(ds, rec_scene.token, path, start, stop, predictor)
    url = f"http://{host}:{port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{port + 1}%2Fproxy"
    out.print(f"serving {path} at {url} (Ctrl-C stops)")
    with contextlib.suppress(KeyboardInterrupt):
        subprocess.run([rerun_executable(), "--serve-web", "--bind", host, "--web-viewer-port", str(port), "--port", str(port + 1), str(path)], check=False)

"""A scene recorded through the pipeline to a file, to a spawned native viewer, or to the web viewer."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Optional

from rich.console import Console

from occmodel.eval.regions import DEFAULT_REGION

err = Console(stderr=True)
out = Console(soft_wrap=True)  # URLs and paths stay whole, copyable


def record_to_file(ds, scene_token: str, path: Path, start: int = 0, stop: Optional[int] = None, predictor=None,
                   region: str = DEFAULT_REGION, **kw):
    """``kw``: more of ``occviz.pipeline.run.record``'s options (``wrap``, ``audit``)."""
    return _record(ds, scene_token, start, stop, predictor, region, save=path, **kw)


def record_to_viewer(ds, scene_token: str, start: int = 0, stop: Optional[int] = None, predictor=None,
                     region: str = DEFAULT_REGION, **kw):
    from occviz.sinks.rerun.sink import spawn_viewer
    from occviz.system import children

    stats = _record(ds, scene_token, start, stop, predictor, region, viewer=spawn_viewer, **kw)
    out.print("the viewer is open; close its window (or Ctrl-C) to end")
    with contextlib.suppress(KeyboardInterrupt):
        for proc in children.live():  # the viewer is our child: it ends with us, so we wait for it
            children.wait(proc)
    return stats


def _record(ds, scene_token: str, start: int, stop: Optional[int], predictor, region: str, **target):
    """One scene through ``occviz.pipeline.run.record`` under a progress bar named after the scene."""
    from rich.progress import Progress

    from occviz.pipeline.run import record, scene_items, summarise

    name = ds.scene(scene_token).name
    items = scene_items(ds, scene_token, start, stop)
    summary = (lambda stats: summarise(name, predictor, stats)) if predictor else None
    with Progress(console=err, transient=True) as bar:
        task = bar.add_task(name, total=len(items))
        return record(ds, items, predictor, region, name=name, summary=summary,
                      on_frame=lambda i, total: bar.update(task, completed=i), **target)


def recording_path(ds, rec_scene) -> Path:
    """``recordings/<scene name>.rrd`` in the working directory (the name checked as a file name)."""
    from occviz.system.outputs import ensure_dir
    from occviz.system.safe_paths import output_file

    folder = ensure_dir(Path("recordings"), "recordings/ (in the working directory; or use --save FILE)")
    return output_file(folder, rec_scene.name, source=f"{ds.version}/scene.json scene {rec_scene.token}")


def serve_web(ds, rec_scene, start: int, stop: Optional[int], host: str, port: int, predictor=None,
              region: str = DEFAULT_REGION, **kw) -> None:
    """Write the recording under recordings/, then serve it with the web viewer bound to ``host``
    (the SDK's own web server listens on every interface; the rerun CLI lets us bind one)."""
    from occmodel.runtime.errors import DataError
    from occviz.system import children, ports
    from occviz.sinks.rerun.sink import rerun_executable

    ports.require_free(host, port, f"--port {port}")  # before the recording is made, not after
    ports.require_free(host, port + 1, f"--port {port} + 1 (Rerun's gRPC port)")
    path = recording_path(ds, rec_scene)
    record_to_file(ds, rec_scene.token, path, start, stop, predictor, region, **kw)
    url = f"http://{host}:{port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{port + 1}%2Fproxy"
    proc = children.spawn([rerun_executable(), "--serve-web", "--bind", host, "--web-viewer-port", str(port), "--port", str(port + 1), str(path)])
    ports.wait_listening(proc, host, [port, port + 1], "rerun --serve-web")
    out.print(f"serving {path} at {url} (Ctrl-C stops)")
    with contextlib.suppress(KeyboardInterrupt):
        code = children.wait(proc)
        if code != 0:
            raise DataError(f"rerun --serve-web stopped with exit code {code}")

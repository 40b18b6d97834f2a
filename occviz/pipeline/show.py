"""Show one scene, whoever asks (``occviz scene`` or a session): the Viser page, or Rerun (a saved
.rrd, the web viewer, the native viewer, or a file when there is no screen)."""

from __future__ import annotations

import time
from pathlib import Path

from occmodel.eval.regions import DEFAULT_REGION


def serve_until_interrupted(app, out) -> None:
    """Block while the Viser app serves; Ctrl-C stops it."""
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        out.print("stopping")
    finally:
        app.stop()


def serve_viser(ds, scene, start: int, stop: int | None, sources, out, *, region: str = DEFAULT_REGION, host: str = "127.0.0.1",
                port: int = 8080, layers=None, mask_mode: str = "all", label: str | None = None, block: bool = True):
    """Serve the Viser page for ``scene`` (a SceneRecord) frames start..stop; with ``block`` until Ctrl-C.
    Returns the ViserApp."""
    from occviz.pipeline.run import check_coverage, scene_items
    from occviz.sinks.viser import ViserApp

    check_coverage(sources, scene_items(ds, scene.token, start, stop), scene.name)  # before serving, not on the page
    app = ViserApp(ds, scene.token, sources, start=start, stop=stop, region=region, host=host, port=port,
                   show=layers, mask_mode=mask_mode)
    url = app.serve()
    out.print(f"{label or ''}{scene.name}: keyframes {app.indices[0]}..{app.indices[-1]} at {url} (Ctrl-C stops)")
    if block:
        serve_until_interrupted(app, out)
    return app


def show_rerun(ds, scene, start: int, stop: int | None, sources, out, *, save: Path | None = None, web: bool = False,
               host: str = "127.0.0.1", port: int = 9090, region: str = DEFAULT_REGION) -> None:
    """Record ``scene`` to ``save``, to the web viewer (``web``), or to the native viewer; without a
    screen, to recordings/<scene>.rrd, saying so."""
    from occviz.sinks.rerun.app import record_to_file, record_to_viewer, recording_path, serve_web
    from occviz.sinks.rerun.sink import has_display

    if save is not None:
        stats = record_to_file(ds, scene.token, save, start, stop, sources, region)
        out.print(f"wrote {stats.frames} keyframes of {scene.name} to {save}{stats.note}")
    elif web:
        serve_web(ds, scene, start, stop, host, port, sources, region)
    elif not has_display():
        path = recording_path(ds, scene)
        stats = record_to_file(ds, scene.token, path, start, stop, sources, region)
        out.print(f"no display here: wrote {stats.frames} keyframes of {scene.name} to {path}{stats.note}; "
                  f"open it with `rerun {path}` on a machine with a screen, or use --web", soft_wrap=True)
    else:
        record_to_viewer(ds, scene.token, start, stop, sources, region)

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


def viser_describe(ds, scene: str, sources, region: str = DEFAULT_REGION, audits: dict | None = None):
    """The Viser app's frames from the pipeline: ``describe(indices)`` yields (index, FrameLayers,
    OccupancyGT or None, {load, describe} seconds) for keyframes of ``scene``, in order. ``audits``: sample
    token -> the label audit of that keyframe, added as its audit/<check> layers."""
    from occviz.layers.frame import describe_frame, source_list
    from occmodel.pipeline.frames import check_coverage
    from occviz.pipeline.run import results, scene_items

    sources = source_list(sources)
    name, every = ds.scene(scene).name, scene_items(ds, scene)

    def describe(indices):
        items = [every[i] for i in indices]
        check_coverage(sources, items, f"the {{n}} keyframes of {name}")  # a folder without the frame: said on the page, not a traceback
        for r in results(ds, items, sources, region):
            t0 = time.perf_counter()
            layers, _ = describe_frame(r, sources)
            if audits:
                from occviz.layers.audit import add_audit_layers

                add_audit_layers(layers, audits)
            spent = r.seconds["predict"] + r.seconds["score"] + time.perf_counter() - t0
            yield r.item.index, layers, r.frame.gt, {"load": r.seconds["load"], "describe": spent}

    return describe


def viser_app(ds, scene: str, sources=None, *, region: str = DEFAULT_REGION, audits: dict | None = None, **kw):
    """A ``ViserApp`` of ``scene`` (token or name) whose frames come from the pipeline (with ``audits``, the
    label audit's layers too)."""
    from occviz.sinks.viser import ViserApp

    from occviz.layers.names import audit as audit_layer

    ran = next(iter(audits.values())).results if audits else {}  # a box check without annotations has no layer
    return ViserApp(ds, scene, sources, describe=viser_describe(ds, scene, sources, region, audits),
                    audit=[audit_layer(c) for c, r in ran.items() if r is not None], **kw)


def serve_viser(ds, scene, start: int, stop: int | None, sources, out, *, region: str = DEFAULT_REGION, host: str = "127.0.0.1",
                port: int = 8080, layers=None, mask_mode: str = "all", label: str | None = None, block: bool = True,
                find: str | None = None, initial: int | None = None, audit=None):
    """Serve the Viser page for ``scene`` (a SceneRecord) frames start..stop; with ``block`` until Ctrl-C.
    ``find``: a query for the page's find box; ``initial``: the frame shown first; ``audit``: label-audit
    checks to show as layers (the scene is audited before the page is served). Returns the ViserApp."""
    from occmodel.pipeline.frames import check_coverage
    from occviz.pipeline.run import scene_items

    check_coverage(sources, scene_items(ds, scene.token, start, stop), f"the {{n}} keyframes of {scene.name}")  # before serving, not on the page
    audits = None
    if audit:
        from occviz.pipeline.audit import scene_audits

        audits = scene_audits(ds, [scene.token], audit)
    app = viser_app(ds, scene.token, sources, start=start, stop=stop, region=region, host=host, port=port,
                    show=layers, mask_mode=mask_mode, find=find or "", initial=initial, audits=audits)
    url = app.serve()
    out.print(f"{label or ''}{scene.name}: keyframes {app.indices[0]}..{app.indices[-1]} at {url} (Ctrl-C stops)")
    if block:
        serve_until_interrupted(app, out)
    return app


def show_rerun(ds, scene, start: int, stop: int | None, sources, out, *, save: Path | None = None, web: bool = False,
               host: str = "127.0.0.1", port: int = 9090, region: str = DEFAULT_REGION, audit=None) -> None:
    """Record ``scene`` to ``save``, to the web viewer (``web``), or to the native viewer; without a
    screen, to recordings/<scene>.rrd, saying so. ``audit``: label-audit checks to record as layers."""
    from occmodel.runtime.console import count, rate
    from occviz.pipeline.recordings import record_to_file, record_to_viewer, recording_path, serve_web
    from occviz.pipeline.run import comparison_text
    from occviz.sinks.rerun.sink import has_display

    kw = {}
    if audit:
        from occviz.pipeline.audit import audit_options

        kw = audit_options(ds, [scene.token], audit)
    t0 = time.perf_counter()
    if save is not None:
        stats = record_to_file(ds, scene.token, save, start, stop, sources, region, **kw)
        out.print(f"wrote {count(stats.frames, 'keyframe')} of {scene.name} to {save} in {rate(stats.frames, time.perf_counter() - t0)}"
                  f"{stats.note}", soft_wrap=True, highlight=False, markup=False)
    elif web:
        serve_web(ds, scene, start, stop, host, port, sources, region, **kw)
        return
    elif not has_display():
        path = recording_path(ds, scene)
        stats = record_to_file(ds, scene.token, path, start, stop, sources, region, **kw)
        out.print(f"no display here: wrote {count(stats.frames, 'keyframe')} of {scene.name} to {path} in "
                  f"{rate(stats.frames, time.perf_counter() - t0)}{stats.note}; open it with `rerun {path}` on a machine "
                  "with a screen, or use --web", soft_wrap=True, highlight=False, markup=False)
    else:
        record_to_viewer(ds, scene.token, start, stop, sources, region, **kw)  # the viewer shows the summary
        return
    text = comparison_text(scene.name, sources, stats)
    if text:  # a comparison: the summary the recording holds, printed too
        out.print(text, soft_wrap=True, highlight=False, markup=False)

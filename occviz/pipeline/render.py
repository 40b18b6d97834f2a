"""``occviz render``: keyframes through the pipeline into pictures (an MP4, one PNG, or a folder of PNGs)."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from occmodel.eval.regions import DEFAULT_REGION
from occmodel.runtime.errors import DataError
from occmodel.pipeline.frames import check_coverage
from occviz.pipeline.run import Item, RecordStats, results, run, scene_items

# --mask as the viewer's mask modes (what pred, GT and errors are cut to)
MASKS = {"camera": "camera-visible", "lidar": "LiDAR-visible", "none": "all"}
OUTPUT_KINDS = "a .mp4 (a video), a .png (one keyframe) or a folder (a PNG per keyframe)"

err = Console(stderr=True)


def output_kind(out: Path) -> str:
    """mp4 | png | folder; an unknown extension is bad input (one line), not a folder named `x.gif`."""
    suffix = out.suffix.lower()
    if suffix in (".mp4", ".png"):
        return suffix[1:]
    if suffix and not out.is_dir():
        raise DataError(f"{out}: unknown extension {suffix!r}; --out takes {OUTPUT_KINDS}")
    return "folder"


def render_items(ds, token: str | None, frame: int | None, frames: int | None, kind: str) -> tuple[object, list[Item]]:
    """The keyframes to draw: a sample token is that keyframe for a .png and the scene from it otherwise;
    a scene is all its keyframes, or ``--frame N`` alone."""
    scene, start = ds.resolve(token)
    tokens = [it.sample_token for it in scene_items(ds, scene.token)]
    is_sample = token is not None and start < len(tokens) and tokens[start] == token and token != scene.token \
        and token != scene.name
    if frame is not None:
        if is_sample:
            raise DataError(f"--frame {frame} picks a keyframe of a scene; {token} is already a sample token")
        if not 0 <= frame < len(tokens):
            raise DataError(f"--frame {frame}: {scene.name} has keyframes 0..{len(tokens) - 1}")
        return scene, scene_items(ds, scene.token, frame, frame + 1)
    if kind == "png":
        if not is_sample and len(tokens) > 1:
            raise DataError(f"{scene.name} has {len(tokens)} keyframes and a .png holds one: give a sample token, "
                            f"--frame N, or an .mp4 / a folder")
        return scene, scene_items(ds, scene.token, start, start + 1)
    stop = None if frames is None else start + frames
    return scene, scene_items(ds, scene.token, start, stop)


def render(ds, title: str, items: list[Item], out: Path, sources=None, *, size=(1920, 1080), fps: float | None = None,
           camera=None, overlay: str = "lidar", mask: str = "none", region: str = DEFAULT_REGION,
           progress: bool = True, audits: dict | None = None) -> RecordStats:
    """Draw ``items`` into ``out`` (written atomically, with its JSON sidecar); ``title`` names them in
    messages and the progress bar (a scene's name, a session's). ``audits``: sample token -> the label audit
    of that keyframe, its flagged voxels drawn over the 3D ground truth."""
    from occviz.sinks.filtered import FilteredSink
    from occviz.sinks.render import CameraSpec, open_output
    from occviz.sinks.render.sink import RenderSink
    from occviz.sinks.render.video import KEYFRAME_FPS

    if mask not in MASKS:
        raise DataError(f"--mask {mask}: expected one of {', '.join(MASKS)}")
    check_coverage(sources, items, f"the {{n}} keyframes of {title}")
    with open_output(out, size, fps or KEYFRAME_FPS) as output:
        pictures = sink = RenderSink(output, size, camera or CameraSpec(), overlay, count=len(items))
        if MASKS[mask] != "all":
            sink = FilteredSink(sink, None, MASKS[mask], load_gt=lambda L: ds.occ.load(L.scene_name, L.sample_token))
        if audits:
            from occviz.sinks.audited import AuditedSink

            sink = AuditedSink(sink, audits)
        with Progress(TextColumn("[bold]render"), TextColumn(title), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, transient=True, disable=not progress) as bar:
            task = bar.add_task("", total=len(items))
            stats = run(results(ds, items, sources, region), sink, sources,
                        on_frame=lambda i, n: bar.update(task, completed=i), total=len(items))
    stats.seconds.update(pictures.seconds)  # "log" holds them: drawing and encoding
    return stats

"""occviz command line: thin typer commands over the library."""

from __future__ import annotations

import functools
import os
import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from occmodel.runtime import options as opt
from occmodel.runtime.choices import Backend, Precision, Region, Split
from occmodel.runtime.errors import DataError
from occmodel.eval.audit import CHECKS as AUDIT_CHECKS

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Look inside 3D semantic occupancy: sensors, model, errors.")
err = Console(stderr=True)
out = Console()

Pred = typer.Option(None, "--pred", help="predictions from a folder instead of the model: <dir>/<sample_token>.npz or "
                    "<dir>/<scene>/<sample_token>/labels.npz; twice to compare A and B")
PredName = typer.Option(None, "--pred-name", help="a label for each --pred folder, in order (default: the folder name)")
Checkpoint = typer.Option(None, "--checkpoint", help="model checkpoint (default: the bundled one)")
Device = typer.Option("cpu", "--device", help="torch device for inference")
RegionOption = opt.region(opt.REGION_HELP + " (the metrics, errors and ranking)")
PrecisionOption = opt.precision()


def friendly(fn):
    """Bad input -> one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except DataError as e:
            err.print(f"[red]error:[/red] {escape(str(e))}", highlight=False, soft_wrap=True)  # "[view]" is text, not markup
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            err.print("interrupted")
            raise typer.Exit(130) from None

    return wrapper


def announce(sources, ds) -> None:
    """Say which layout each prediction folder was found in (people check they gave the right one),
    and how many of its files name sample tokens this dataset does not know (another split or dataset)."""
    from occmodel.pipeline.frames import unknown_tokens

    for src in sources or []:
        if src.kind == "directory":
            label = "" if src.name == Path(src.dir.shown).name else f" (labelled {src.name})"
            err.print(f"{src.dir.describe()}{label}", highlight=False, soft_wrap=True, markup=False)
            unknown = unknown_tokens(ds, src)
            if unknown:
                err.print(f"{src.dir.shown}: {len(unknown)} predictions for sample tokens {ds.shown_root} does not know "
                          f"(ignored; e.g. {unknown[0]})", highlight=False, soft_wrap=True, markup=False)


JsonOut = typer.Option(None, "--json", help="also write the rows as JSON to this file ('-': stdout, instead of the table)")


def check_json(json_out: Optional[Path]) -> None:
    """A --json file that cannot be written fails before any work."""
    if json_out is not None and str(json_out) != "-":
        from occmodel.runtime.atomic import check_writable

        check_writable(json_out, f"--json {json_out}", example="list.json")


def show_listing(listing, json_out: Optional[Path]) -> None:
    """A listing as a table (never truncated, also in a pipe) and, with --json, as JSON; --json - prints the
    JSON alone so that stdout parses."""
    from occmodel.runtime.console import print_table, write_json

    if json_out is None or str(json_out) != "-":
        print_table(out, listing.table())
    if json_out is not None:
        write_json(listing.to_json(), json_out)


@app.command("cache")
@friendly
def cache_cmd(clear: bool = typer.Option(False, "--clear", help="remove the table indexes and ground-truth rays (rebuilt when "
                                         "needed); with --stale only what belongs to data that is gone"),
              everything: bool = typer.Option(False, "--all", help="with --clear: the embedded dataset too"),
              stale: bool = typer.Option(False, "--stale", help="with --clear: only entries of data that is gone, "
                                         "killed runs' temporaries and older generators' datasets"),
              json_out: Optional[Path] = JsonOut):
    """What the user cache holds (table indexes, ground-truth rays, the embedded dataset): for which data, size, age."""
    from occmodel.data.cache import default_dataroot
    from occmodel.runtime import caches

    if everything and stale:
        raise DataError("--all and --stale: give one (what --clear removes)")
    if (everything or stale) and not clear:
        raise DataError("--all and --stale say what --clear removes; add --clear")
    current = (default_dataroot(),)
    if clear:
        done = caches.clear(scope="all" if everything else "stale" if stale else "derived", current_datasets=current)
        out.print(f"removed {done['removed']} entries ({caches.size_text(done['bytes'])}) from {caches.cache_root()}",
                  highlight=False, soft_wrap=True)
        return
    check_json(json_out)
    show_listing(caches.listing(current_datasets=current), json_out)


@app.command("list")
@friendly
def list_scenes(dataroot: Optional[Path] = opt.DataRoot, version: Optional[str] = opt.Version, occ_root: Optional[Path] = opt.OccRoot,
                split: Optional[Split] = opt.split(None, "only the scenes of this split: train or val"),
                json_out: Optional[Path] = JsonOut):
    """Print the scenes: token, name, split, keyframes, whether Occ3D ground truth is present."""
    from occmodel.data.dataroot import open_dataset
    from occviz.pipeline.dataset import scene_listing

    check_json(json_out)
    show_listing(scene_listing(open_dataset(dataroot, version, occ_root), split), json_out)


@app.command()
@friendly
def synth(
    out_dir: Path = typer.Option(..., "--out", help="folder to write the dataset into"),
    scenes: int = typer.Option(10, "--scenes", min=1),
    frames: int = typer.Option(20, "--frames", min=1),
    seed: int = typer.Option(0, "--seed", min=0),
):
    """Generate a synthetic dataset in the nuScenes + Occ3D layout."""
    from occmodel.data.synth import generate

    generate(out_dir, scenes=scenes, frames=frames, seed=seed, progress=True)
    from occmodel.runtime.console import count

    out.print(f"wrote {count(scenes, 'scene')} x {count(frames, 'keyframe')} to {out_dir}")


@app.command()
@friendly
def scene(
    token: Optional[str] = typer.Argument(None, help="scene token, scene name (scene-0061) or sample token; default: the first scene"),
    dataroot: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    save: Optional[Path] = typer.Option(None, "--save", help="write a .rrd recording instead of opening a viewer"),
    web: bool = typer.Option(False, "--web", help="serve the Rerun web viewer"),
    host: str = typer.Option("127.0.0.1", "--host", help="address the viewer servers bind to"),
    port: Optional[int] = typer.Option(None, "--port", min=0, max=65535,
                                       help="rerun --web: web viewer port, gRPC the next one (default 9090); viser: page port (default 8080)"),
    backend: Backend = typer.Option(Backend.rerun, "--backend", help="rerun (native or web viewer, .rrd) or viser (browser app)"),
    frames: Optional[int] = typer.Option(None, "--frames", min=1, help="log at most this many keyframes"),
    no_model: bool = typer.Option(False, "--no-model", help="browse data and ground truth only"),
    checkpoint: Optional[Path] = Checkpoint,
    device: str = Device,
    pred: Optional[list[Path]] = Pred,
    pred_name: Optional[list[str]] = PredName,
    region: Region = RegionOption,
    precision: Precision = PrecisionOption,
    audit: bool = typer.Option(False, "--audit", help="also record the label audit's flagged voxels (audit/<check> layers; docs/audit.md)"),
):
    """Stream a scene to Rerun: camera, projected LiDAR, point cloud, ground truth, and the model's
    input, decoder levels, prediction, errors and IoU. --backend viser serves the browser inspection app."""
    from occviz.system.outputs import check_writable
    from occmodel.data.dataroot import open_dataset

    if backend == Backend.viser and (save is not None or web):
        raise DataError("--save and --web are Rerun options; the viser backend serves a page (use --host/--port)")

    if save is not None:
        check_writable(save)
    ds = open_dataset(dataroot, version, occ_root, scene=token)  # embedded: this scene first
    rec_scene, start = ds.resolve(token)
    stop = None if frames is None else start + frames
    from occviz.pipeline.show import serve_viser, show_rerun
    from occviz.pipeline.sources import open_sources

    sources = open_sources(no_model, checkpoint, device, pred, pred_name, precision) or None
    announce(sources, ds)
    checks = AUDIT_CHECKS if audit else None
    if backend == Backend.viser:
        serve_viser(ds, rec_scene, start, stop, sources, out, region=region, host=host, port=8080 if port is None else port,
                    audit=checks)
    else:
        show_rerun(ds, rec_scene, start, stop, sources, out, save=save, web=web, host=host, port=9090 if port is None else port,
                   region=region, audit=checks)


@app.command()
@friendly
def export(
    scenes: Optional[list[str]] = typer.Argument(None, help="scene names or tokens (default: every scene)"),
    out_dir: Path = typer.Option(..., "--out", help="folder for the recordings (<scene>.rrd each; created if missing)"),
    dataroot: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    frames: Optional[int] = typer.Option(None, "--frames", min=1, help="at most this many keyframes per scene"),
    no_model: bool = typer.Option(False, "--no-model", help="data and ground truth only"),
    checkpoint: Optional[Path] = Checkpoint,
    device: str = Device,
    pred: Optional[list[Path]] = Pred,
    pred_name: Optional[list[str]] = PredName,
    region: Region = RegionOption,
    precision: Precision = PrecisionOption,
    audit: bool = typer.Option(False, "--audit", help="also record the label audit's flagged voxels (audit/<check> layers; docs/audit.md)"),
):
    """Write one .rrd per scene with every layer (inference included)."""
    from occmodel.runtime.console import count, rate
    from occmodel.data.dataroot import open_dataset
    from occviz.pipeline.export import export_scenes
    from occviz.pipeline.sources import open_sources

    ds = open_dataset(dataroot, version, occ_root)
    predictor = open_sources(no_model, checkpoint, device, pred, pred_name, precision) or None
    announce(predictor, ds)
    for name, path, stats in export_scenes(ds, scenes or [], out_dir, predictor, frames, region, audit=AUDIT_CHECKS if audit else None):
        spent = sum(stats.seconds.values())  # reading, the model and scores, logging: the scene's time
        out.print(f"wrote {count(stats.frames, 'keyframe')} of {name} to {path} in {rate(stats.frames, spent)}{stats.note}",
                  soft_wrap=True, highlight=False, markup=False)


@app.command()
@friendly
def worst(
    out_file: Path = typer.Option(..., "--out", help="the .rrd to write (the N worst frames in rank order)"),
    split: Split = opt.split(),
    top: int = typer.Option(10, "--top", min=1, help="how many of the worst frames to record"),
    by: str = typer.Option("miou", "--by", help="miou, rayiou (the frame's own RayIoU), mave or occscore (OpenOcc v2 ground truth, predictions with flow), or class:<name> for one class's IoU (e.g. class:car)"),
    night: bool = typer.Option(False, "--night", help="rank night scenes only"),
    dataroot: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    checkpoint: Optional[Path] = Checkpoint,
    device: str = Device,
    pred: Optional[list[Path]] = Pred,
    pred_name: Optional[list[str]] = PredName,
    region: Region = RegionOption,
    precision: Precision = PrecisionOption,
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the ranking as JSON to this file ('-': stdout, instead of the table)"),
):
    """Score every frame of a split, print the ranking, record the N worst frames (rank timeline).
    With two --pred folders the frames are ranked by A and recorded with the comparison."""
    from occmodel.runtime.console import count, print_table, write_json
    from occviz.pipeline.ranking import Criterion, rank_split, ranking_json, ranking_table, write_worst
    from occmodel.data.dataroot import open_dataset
    from occviz.system.outputs import check_writable
    from occviz.pipeline.sources import open_sources

    check_writable(out_file)
    check_json(json_out)
    Criterion.parse(by)  # a typo fails now, not after scoring the whole split
    ds = open_dataset(dataroot, version, occ_root)
    predictor = open_sources(False, checkpoint, device, pred, pred_name, precision)
    announce(predictor, ds)
    ranking = rank_split(ds, split, predictor, by, night, region, keep=top)
    to_stdout = json_out is not None and str(json_out) == "-"
    if not to_stdout:
        print_table(out, ranking_table(ranking, top))
    stats = write_worst(ds, ranking, top, out_file, predictor, region)
    if json_out is not None:
        write_json(ranking_json(ranking, top), json_out)
    (err if to_stdout else out).print(f"wrote the {count(stats.frames, 'worst frame')} to {out_file} (rank timeline)", soft_wrap=True,
                                      highlight=False, markup=False)


@app.command()
@friendly
def find(
    has: Optional[list[str]] = typer.Option(None, "--has", help="a class the keyframe holds (repeatable: all of them), e.g. bus"),
    within: Optional[float] = typer.Option(None, "--within", help="only what lies within 20 or 40 m of the ego (a distance band edge)"),
    in_view: bool = typer.Option(False, "--in-view", help="only what some camera sees (its centre projects into an image)"),
    camera: Optional[str] = typer.Option(None, "--camera", help="only what this camera sees, e.g. CAM_FRONT (implies --in-view)"),
    min_voxels: int = typer.Option(1, "--min-voxels", help="at least this many voxels of each --has class"),
    outside_mask: bool = typer.Option(False, "--outside-mask", help="count voxels outside mask_camera (default: inside it)"),
    box: Optional[list[str]] = typer.Option(None, "--box", help="a 3D box of this nuScenes category (vehicle.car), prefix (vehicle) "
                                            "or Occ3D class (car); repeatable"),
    scene_desc: Optional[str] = typer.Option(None, "--scene-desc", help="the scene description holds this text (case-insensitive), e.g. night"),
    scene_name: Optional[str] = typer.Option(None, "--scene", help="only this scene (name or token)"),
    split: Optional[Split] = opt.split(None, "only this split: train or val"),
    where: Optional[list[str]] = typer.Option(None, "--where", help="FIELD OP NUMBER, terms joined by and: voxels.<class>, boxes.<name>, and scores "
                                              "of --pred or --checkpoint (default: the bundled model) miou, iou, rayiou, <class>_iou "
                                              "(fractions), e.g. \"miou < 0.3\""),
    limit: Optional[int] = typer.Option(None, "--limit", help="at most this many matches (the first, in the dataset's order)"),
    dataroot: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    checkpoint: Optional[Path] = Checkpoint,
    device: str = Device,
    pred: Optional[list[Path]] = typer.Option(None, "--pred", help="predictions to score for --where's score fields (a folder, "
                                              "either layout); the recording and pictures show them too"),
    region: Region = RegionOption,
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the matches as JSON to this file ('-': stdout, instead of the table)"),
    out_file: Optional[Path] = typer.Option(None, "--out", help="record the matches to this .rrd, in match order (rank timeline)"),
    session_out: Optional[Path] = typer.Option(None, "--session", help="write a session file (sessions/*.toml) listing the matches"),
    render_dir: Optional[Path] = typer.Option(None, "--render", help="draw a PNG per match into this folder (occviz render's pictures)"),
):
    """The keyframes that hold what you look for: classes by distance, camera and mask, 3D boxes, scene
    descriptions, and with predictions their scores. Answered from a content index of the dataset (built once,
    cached). Query options and fields: docs/find.md."""
    from occmodel.pipeline.query import Query, check_values, parse_where
    from occmodel.runtime.atomic import check_writable
    from occmodel.runtime.console import count, print_table, write_json
    from occmodel.data.dataroot import open_dataset
    from occviz.pipeline.find import find as run_find, find_json, find_listing, render_found, write_found

    q = check_values(Query(has=tuple(has or ()), within=within, in_view=in_view, camera=camera, min_voxels=min_voxels,
                           outside_mask=outside_mask, box=tuple(box or ()), scene_desc=scene_desc, scene=scene_name, split=split,
                           where=tuple(c for w in where or () for c in parse_where(w)), limit=limit))
    check_json(json_out)
    for path, flag, example in ((out_file, "--out", "found.rrd"), (session_out, "--session", "found.toml")):
        if path is not None:
            check_writable(path, f"{flag} {path}", example=example)
    if render_dir is not None and render_dir.exists() and (not render_dir.is_dir() or any(render_dir.iterdir())):
        raise DataError(f"--render {render_dir}: {'is a file' if not render_dir.is_dir() else 'the folder is not empty'}; give a new or empty folder")
    if pred and checkpoint is not None:
        raise DataError("--checkpoint and --pred: choose one (a model to run, or folders of predictions)")
    ds = open_dataset(dataroot, version, occ_root)
    sources = None
    if pred or checkpoint is not None or q.needs_scores:
        from occviz.pipeline.sources import open_sources

        sources = open_sources(False, checkpoint, device, pred or (), ())
        announce(sources, ds)
    found = run_find(ds, q, sources, region)
    to_stdout = json_out is not None and str(json_out) == "-"
    if not to_stdout:
        print_table(out, find_listing(found).table())
    if json_out is not None:
        write_json(find_json(found), json_out)
    say = err if to_stdout else out
    wanted = [p for p in (out_file, session_out, render_dir) if p is not None]
    if not found.matches:
        if wanted:
            say.print(f"no keyframe matches: nothing written to {', '.join(map(str, wanted))}", soft_wrap=True, highlight=False, markup=False)
        return
    if out_file is not None:
        stats = write_found(ds, found, out_file, sources, region)
        say.print(f"wrote {count(stats.frames, 'keyframe')} to {out_file} (rank timeline: match order)", soft_wrap=True,
                  highlight=False, markup=False)
    if session_out is not None:
        from occmodel.runtime.atomic import write_text
        from occviz.sessions import matches_session

        write_text(session_out, matches_session(session_out.stem, q.text(), [m.sample_token for m in found.matches], dataroot,
                                                version, occ_root, tuple(pred or ()), checkpoint, model=sources is not None))
        say.print(f"wrote {session_out} (occviz session {session_out})", soft_wrap=True, highlight=False, markup=False)
    if render_dir is not None:
        stats = render_found(ds, found, render_dir, sources, region)
        say.print(f"wrote {count(stats.frames, 'picture')} to {render_dir}", soft_wrap=True, highlight=False, markup=False)


@app.command()
@friendly
def session(
    path: Path = typer.Argument(..., help="a session file, e.g. sessions/demo.toml"),
    dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="override the session's data source with this nuScenes root"),
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    frames: Optional[int] = typer.Option(None, "--frames", min=1, help="override select.frames"),
    top: Optional[int] = typer.Option(None, "--top", min=1, help="override select.worst.top"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="override output.dir"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="override model.checkpoint"),
    pred: Optional[list[Path]] = typer.Option(None, "--pred", help="override model.pred (prediction folders; twice to compare)"),
    backend: Optional[Backend] = typer.Option(None, "--backend", help="override view.backend (rerun or viser)"),
    host: Optional[str] = typer.Option(None, "--host", help="override view.host"),
    port: Optional[int] = typer.Option(None, "--port", help="override view.port (0 = any free port)"),
    region: Optional[Region] = typer.Option(None, "--region", help="override model.region: " + opt.REGION_HELP),
    precision: Optional[Precision] = typer.Option(None, "--precision", help="override model.precision (fp32 | bf16)"),
):
    """Run an inspection described by a session file (sessions/*.toml)."""
    from occviz.sessions import load_session, run_session

    s = load_session(path).with_overrides(dataroot=dataroot, version=version, occ_root=occ_root, frames=frames, top=top,
                                          out_dir=out_dir, checkpoint=checkpoint, backend=backend, host=host, port=port,
                                          pred=tuple(pred) if pred else None, region=region, precision=precision)
    run_session(s, out)


@app.command()
@friendly
def stats(
    dataroot: Optional[Path] = opt.DataRoot,
    real: Optional[Path] = typer.Option(None, "--real", help="the real Occ3D labels.npz to compare with "
                                        "(default: ../shared/data/occ3d-real/labels.npz beside the checkout, else its SOURCE.md figures)"),
):
    """Occ3D label statistics (occupied, mask sizes, class shares, z-profile) beside a real Occ3D frame."""
    from occmodel.data import stats as S

    if dataroot is None:
        from occmodel.data.cache import embedded_dataroot

        root, shown = embedded_dataroot(progress=True), "<embedded dataset>"
    else:
        root, shown = dataroot, str(dataroot)
    if real is not None and not real.is_file():
        raise DataError(f"--real {real}: no such file; pass an Occ3D labels.npz")
    typer.echo(S.report(S.of_dataset(root, shown), S.real_frame(real or S.default_real_labels()), shown))


@app.command()
@friendly
def render(
    token: Optional[str] = typer.Argument(None, help="scene name or token, or a sample token; default: the first scene"),
    out_path: Path = typer.Option(..., "--out", help="FILE.mp4 (a video), FILE.png (one keyframe) or a folder (a PNG per keyframe)"),
    frame: Optional[int] = typer.Option(None, "--frame", help="only keyframe N of the scene (e.g. for a .png)"),
    frames: Optional[int] = typer.Option(None, "--frames", min=1, help="at most this many keyframes"),
    view: str = typer.Option("chase", "--view", help="the 3D views' camera: chase (behind and above the ego) | top | orbit"),
    eye: Optional[str] = typer.Option(None, "--eye", help="X,Y,Z: the 3D camera's position in the ego frame (metres)"),
    look_at: Optional[str] = typer.Option(None, "--look-at", help="X,Y,Z: the point it looks at (ego frame, metres)"),
    fov: Optional[float] = typer.Option(None, "--fov", help="its horizontal field of view in degrees"),
    overlay: str = typer.Option("lidar", "--overlay", help="over the camera images: lidar | pred | errors | none"),
    mask: str = typer.Option("none", "--mask", help="cut prediction, GT and errors to the camera | lidar visibility mask, or none"),
    size: str = typer.Option("1920x1080", "--size", help="WxH of each picture (at least 1280x720; even for .mp4)"),
    fps: Optional[float] = typer.Option(None, "--fps", min=0.1, help="video frame rate (default: the keyframe rate, 2 Hz)"),
    dataroot: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    no_model: bool = typer.Option(False, "--no-model", help="ground truth and cameras only"),
    checkpoint: Optional[Path] = Checkpoint,
    device: str = Device,
    pred: Optional[list[Path]] = Pred,
    pred_name: Optional[list[str]] = PredName,
    region: Region = RegionOption,
    precision: Precision = PrecisionOption,
    audit: bool = typer.Option(False, "--audit", help="draw the label audit's flagged voxels over the 3D ground truth (docs/audit.md)"),
):
    """Draw pictures or a video on the CPU, with no display: the six cameras, 3D ground truth | prediction |
    errors, BEV and the frame's scores, with a JSON sidecar describing every panel's camera."""
    from occmodel.data.dataroot import open_dataset
    from occmodel.runtime.console import count, rate
    from occviz.pipeline.render import MASKS, output_kind, render as render_frames, render_items
    from occviz.pipeline.run import comparison_text
    from occviz.pipeline.sources import open_sources
    from occviz.sinks.render import camera_spec, parse_size
    from occviz.sinks.render.sink import OVERLAYS

    # every option is checked before data is prepared or a model loaded
    kind = output_kind(out_path)
    spec = camera_spec(view, eye, look_at, fov)
    wh = parse_size(size, even=kind == "mp4")
    if overlay not in OVERLAYS:
        raise DataError(f"--overlay {overlay}: expected one of {', '.join(OVERLAYS)}")
    if mask not in MASKS:
        raise DataError(f"--mask {mask}: expected one of {', '.join(MASKS)}")
    if kind != "folder":
        from occmodel.runtime.atomic import check_writable

        check_writable(out_path, str(out_path), example="scene.mp4")
    ds = open_dataset(dataroot, version, occ_root, scene=token)
    rec_scene, items = render_items(ds, token, frame, frames, kind)
    sources = open_sources(no_model, checkpoint, device, pred, pred_name, precision) or None
    announce(sources, ds)
    audits = None
    if audit:
        from occviz.pipeline.audit import scene_audits

        audits = scene_audits(ds, [rec_scene.token], AUDIT_CHECKS)
    t0 = time.perf_counter()
    stats = render_frames(ds, rec_scene.name, items, out_path, sources, size=wh, fps=fps, camera=spec, overlay=overlay,
                          mask=mask, region=region, audits=audits)
    out.print(f"wrote {count(stats.frames, 'keyframe')} of {rec_scene.name} to {out_path} in "
              f"{rate(stats.frames, time.perf_counter() - t0)}{stats.note}", soft_wrap=True, highlight=False, markup=False)
    text = comparison_text(rec_scene.name, sources, stats)
    if text:  # a comparison: the A, B and B − A summary a recording of these frames holds
        out.print(text, soft_wrap=True, highlight=False, markup=False)


@app.command()
@friendly
def audit(
    split: Optional[Split] = opt.split(None, "audit every keyframe of this split: train or val (default: val)"),
    scene_name: Optional[str] = typer.Option(None, "--scene", help="audit one scene (name or token) instead of a split"),
    check: Optional[list[str]] = typer.Option(None, "--check", help="only these checks (repeat it): missing, unsupported, "
                                              "outside_box, trail, unobserved, mask_camera (default: all)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="write per keyframe and check the counts and flagged voxels "
                                            "(x, y, z indices) to this file ('-': stdout, instead of the table)"),
    top: int = typer.Option(10, "--top", min=1, help="how many of the worst keyframes the table shows"),
    by: Optional[str] = typer.Option(None, "--by", help="rank by one check's count (default: all checks' total)"),
    dataroot: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
):
    """Check the ground truth against the sensors: labels missing where the LiDAR hit, labels with no return,
    movable classes outside every box, trails, labels outside both masks, mask_camera against Occ3D's rule.
    Prints the worst keyframes (docs/audit.md defines each check)."""
    from occmodel.pipeline.audit import check_by, parse_checks
    from occviz.pipeline.audit import run_audit
    from occmodel.data.dataroot import open_dataset

    if split is not None and scene_name is not None:
        raise DataError("--split and --scene: give one of them")
    checks = parse_checks(check)
    check_by(by, checks)
    check_json(json_out)
    ds = open_dataset(dataroot, version, occ_root, scene=scene_name if scene_name is not None else False)
    run_audit(ds, checks, split=str(split or Split.val), scene=scene_name, top=top, json_out=json_out, out=out, err=err, by=by)


bench_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Viewer benchmarks.")
app.add_typer(bench_app, name="bench")


@bench_app.command("voxels")
@friendly
def bench_voxels(
    labels: Path = typer.Argument(..., help="an Occ3D labels.npz to draw"),
    frames: int = typer.Option(20, "--frames", min=1),
):
    """Compare VoxelGridMap, Points3D and Boxes3D for drawing voxels: logging time and file size."""
    from occviz.bench.voxels import bench_voxel_logging, format_voxel_table

    typer.echo(format_voxel_table(bench_voxel_logging(labels, frames)))


@bench_app.command("scene")
@friendly
def bench_scene(
    token: Optional[str] = typer.Argument(None, help="scene token or name (default: the first scene)"),
    dataroot: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    frames: int = typer.Option(20, "--frames", min=1, help="keyframes to export"),
    viser_frames: int = typer.Option(5, "--viser-frames", min=0, help="keyframes to switch between in Viser (0: skip)"),
    checkpoint: Optional[Path] = Checkpoint,
    device: str = Device,
    save: Optional[Path] = typer.Option(None, "--save", help="keep the exported .rrd here"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch intra-op threads (default: torch's choice)"),
    attribution_cost: int = typer.Option(0, "--attribution-cost", min=0,
                                         help="also export N times each with the why-missed attribution off and on, alternating, and report its cost"),
):
    """A scene with inference and all layers to .rrd (time split, size per frame), then Viser's
    frame-switch latency as the server and a connected client see it."""
    import torch

    from occviz.bench.scene import bench_export, bench_viser, format_scene_bench
    from occmodel.data.dataroot import open_dataset
    from occviz.pipeline.sources import load_predictor

    if threads is not None:
        from occmodel.runtime.threads import set_threads

        set_threads(threads)  # explicit: the viewer's default of one thread must not override it

    ds = open_dataset(dataroot, version, occ_root)
    rec, _ = ds.resolve(token)
    predictor = load_predictor(checkpoint, device)
    export = bench_export(ds, rec.token, predictor, frames, save)
    viser = bench_viser(ds, rec.token, predictor, viser_frames) if viser_frames > 1 else None
    what = f"{rec.name}, checkpoint {checkpoint or 'bundled'}, device {device}, {os.cpu_count()} CPUs, {torch.get_num_threads()} torch threads"
    typer.echo(format_scene_bench(export, viser, what))
    if attribution_cost:
        from occviz.bench.scene import bench_attribution_cost, format_attribution_cost

        typer.echo("\n" + format_attribution_cost(bench_attribution_cost(ds, rec.token, predictor, frames, attribution_cost)))


@bench_app.command("render")
@friendly
def bench_render_cmd(
    token: Optional[str] = typer.Argument(None, help="scene name or token (default: the first scene)"),
    dataroot: Optional[Path] = opt.DataRoot,
    frames: int = typer.Option(20, "--frames", min=1, help="keyframes to render"),
    size: str = typer.Option("1920x1080", "--size", help="WxH of each picture"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch threads (default: the viewer's)"),
):
    """A scene with the bundled model to an H.264 MP4: wall time, split into reading, model, layers, drawing, encoding."""
    from occmodel.bench.machine import describe, machine
    from occmodel.data.dataroot import open_dataset
    from occviz.bench.render import bench_render, format_render_bench
    from occviz.pipeline.sources import open_sources
    from occviz.sinks.render import parse_size

    wh = parse_size(size, even=True)
    ds = open_dataset(dataroot, scene=token)
    rec, _ = ds.resolve(token)
    sources = open_sources()
    if threads is not None:
        from occmodel.runtime.threads import set_threads

        set_threads(threads)
    out.print(format_render_bench(bench_render(ds, rec.token, sources, frames, wh), describe(machine())))


@bench_app.command("tables")
@friendly
def bench_tables(
    scale: float = typer.Option(1.0, "--scale", min=0.001, help="fraction of v1.0-trainval's size (1.0: 850 scenes, 2.67M sample_data rows)"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="write (or reuse) the generated tables here and keep them (default: a temporary folder)"),
):
    """Tables of trainval's size: bare json.load vs the reader's first open (index built) and
    second open (index cached), each in its own process (wall time and peak RSS)."""
    from occviz.bench.tables import bench_tables as run, format_tables_bench

    typer.echo(format_tables_bench(run(scale, out_dir, progress=lambda m: err.print(m, highlight=False))))


@bench_app.command("content")
@friendly
def bench_content_cmd(
    scale: float = typer.Option(1.0, "--scale", min=0.001, help="fraction of v1.0-trainval's size (1.0: 850 scenes, 34,000 keyframes)"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="write (or reuse) the tables and linked label files here and keep them (default: a temporary folder)"),
    labels: Optional[Path] = typer.Option(None, "--labels", help="a dataroot whose gts/ label files are linked in turn (default: the embedded dataset)"),
):
    """The content index (occviz find) of a trainval-size dataset: built from every label file, then opened
    from its cache and queried, each in its own process (wall time, CPU time, peak RSS)."""
    from occmodel.bench.machine import describe, machine
    from occviz.bench.content import bench_content, format_content_bench

    r = bench_content(scale, out_dir, labels, progress=lambda m: err.print(m, highlight=False))
    typer.echo(format_content_bench(r, describe(machine())))


def main() -> None:
    from occmodel.runtime.terminate import install

    install()  # SIGTERM unwinds like Ctrl-C: no .partial file left, no child left serving
    app()


if __name__ == "__main__":
    main()

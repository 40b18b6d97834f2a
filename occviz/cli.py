"""occviz command line: thin typer commands over the library."""

from __future__ import annotations

import functools
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from occmodel.data.errors import DataError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Look inside 3D semantic occupancy: sensors, model, errors.")
err = Console(stderr=True)
out = Console()

DataRoot = typer.Option(None, "--dataroot", help="nuScenes root (default: the embedded synthetic dataset)")
Version = typer.Option(None, "--version", help="nuScenes version folder, e.g. v1.0-mini (detected when only one is present)")
OccRoot = typer.Option(None, "--occ-root", help="folder holding Occ3D's gts/ (default: the dataroot)")


def friendly(fn):
    """Bad input -> one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except DataError as e:
            err.print(f"[red]error:[/red] {e}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            err.print("interrupted")
            raise typer.Exit(130) from None

    return wrapper


@app.command("list")
@friendly
def list_scenes(dataroot: Optional[Path] = DataRoot, version: Optional[str] = Version, occ_root: Optional[Path] = OccRoot):
    """Print the scenes: token, name, keyframes, whether Occ3D ground truth is present."""
    from occviz.source import open_dataset

    ds = open_dataset(dataroot, version, occ_root)
    table = Table(title=f"{ds.shown_root} ({ds.version})")
    for col in ("token", "name", "keyframes", "gt", "description"):
        table.add_column(col)
    for s in ds.scenes:
        tokens = ds.sample_tokens(s.token)
        n_gt = sum(ds.has_gt(t) for t in tokens)
        table.add_row(s.token, s.name, str(s.nbr_samples), f"{n_gt}/{len(tokens)}", s.description)
    out.print(table)


@app.command()
@friendly
def synth(
    out_dir: Path = typer.Option(..., "--out", help="folder to write the dataset into"),
    scenes: int = typer.Option(10, "--scenes", min=1),
    frames: int = typer.Option(20, "--frames", min=1),
    seed: int = typer.Option(0, "--seed"),
):
    """Generate a synthetic dataset in the nuScenes + Occ3D layout."""
    from occmodel.data.synth import generate

    generate(out_dir, scenes=scenes, frames=frames, seed=seed, progress=True)
    out.print(f"wrote {scenes} scenes x {frames} keyframes to {out_dir}")


@app.command()
@friendly
def scene(
    token: Optional[str] = typer.Argument(None, help="scene token, scene name (scene-0061) or sample token; default: the first scene"),
    dataroot: Optional[Path] = DataRoot,
    version: Optional[str] = Version,
    occ_root: Optional[Path] = OccRoot,
    save: Optional[Path] = typer.Option(None, "--save", help="write a .rrd recording instead of opening a viewer"),
    web: bool = typer.Option(False, "--web", help="serve the Rerun web viewer"),
    host: str = typer.Option("127.0.0.1", "--host", help="address the web viewer binds to"),
    port: int = typer.Option(9090, "--port", help="web viewer port"),
    frames: Optional[int] = typer.Option(None, "--frames", min=1, help="log at most this many keyframes"),
):
    """Stream a scene to Rerun: camera, projected LiDAR, point cloud, ground-truth voxels."""
    from rich.progress import Progress

    from occviz.outputs import atomic_output, check_writable
    from occviz.record import record_scene
    from occviz.sinks.blueprint import default_blueprint
    from occviz.sinks.rerun_sink import RerunSink, open_recording
    from occviz.source import open_dataset

    if save is not None:
        check_writable(save)
    ds = open_dataset(dataroot, version, occ_root)
    rec_scene, start = ds.resolve(token)
    blueprint = default_blueprint(with_model=False)

    def run(path: Optional[Path], spawn: bool):
        rec = open_recording(rec_scene.name, save=path, blueprint=blueprint, spawn=spawn)
        sink = RerunSink(rec)
        n = len(ds.sample_tokens(rec_scene.token)) - start
        with Progress(console=err, transient=True) as bar:
            task = bar.add_task(f"{rec_scene.name}", total=min(n, frames or n))
            stats = record_scene(ds, rec_scene.token, sink, start=start, stop=None if frames is None else start + frames,
                                 on_frame=lambda i, total: bar.update(task, completed=i))
        sink.close()
        return stats

    if save is not None:
        with atomic_output(save) as tmp:
            stats = run(tmp, spawn=False)
        out.print(f"wrote {stats.frames} keyframes of {rec_scene.name} to {save}")
    elif web:
        serve_web(run, rec_scene.name, host, port)
    else:
        run(None, spawn=True)


def serve_web(run, name: str, host: str, port: int) -> None:
    """Write the recording under recordings/, then serve it with the web viewer bound to ``host``
    (the SDK's own web server listens on every interface; the CLI lets us bind one)."""
    from occviz.outputs import atomic_output

    folder = Path("recordings")
    folder.mkdir(exist_ok=True)
    path = folder / f"{name}.rrd"
    with atomic_output(path) as tmp:
        run(tmp, spawn=False)
    rerun_bin = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    url = f"http://{host}:{port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{port + 1}%2Fproxy"
    out.print(f"serving {path} at {url} (Ctrl-C stops)")
    try:
        subprocess.run([rerun_bin, "--serve-web", "--bind", host, "--web-viewer-port", str(port), "--port", str(port + 1), str(path)], check=False)
    except KeyboardInterrupt:
        pass


def main() -> None:
    app()


if __name__ == "__main__":
    main()

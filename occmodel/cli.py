"""``occmodel`` command line: train, eval, predict, bench engine, bench model, bench train, bench gpu, bench scoring.

Library errors (bad data, bad checkpoint, bad arguments) become one line on stderr and exit code 2.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from occmodel.runtime import options as opt
from occmodel.runtime.choices import Labels, Layout, Precision, Region, Split

app = typer.Typer(add_completion=False, no_args_is_help=True, help="occmodel: train, evaluate and benchmark the occupancy model.")
bench_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Benchmarks (engine layers, whole model).")
app.add_typer(bench_app, name="bench")
console = Console(soft_wrap=True)  # log lines stay whole when written to a file
err = Console(stderr=True)


def _fail(e: Exception) -> None:
    # one line whatever the terminal width (soft_wrap), the message printed as text, not markup;
    # exit 2 like occviz: bad input, not a crash
    err.print(f"[red]error:[/red] {escape(str(e))}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(2)


def _errors() -> tuple[type[BaseException], ...]:
    from occmodel.model.checkpoint import CheckpointError
    from occmodel.runtime.errors import DataError
    from occmodel.eval.metrics import MetricsError

    return (DataError, CheckpointError, MetricsError, ValueError, FileNotFoundError, NotADirectoryError)


def _dataset(data: Optional[Path], version: Optional[str], occ_root: Optional[Path], labels: Optional[Labels] = None):
    """The dataset the options name (the embedded set by default), opened the way occviz opens it."""
    from occmodel.data.dataroot import open_dataset

    return open_dataset(data, version, occ_root, labels=labels)


def _channels(**given: Optional[str]) -> dict:
    out = {}
    for key, text in given.items():
        if text is None:
            continue
        try:
            out[key] = [int(v) for v in text.split(",")]
        except ValueError:
            raise ValueError(f"--{key.replace('_', '-')} must be comma-separated integers, got {text!r}") from None
    return out


def _fine(dec_fine_kernel: Optional[int], sem_fine_kernel: Optional[int], no_fine_se: bool) -> dict:
    out = {"dec_fine_kernel": dec_fine_kernel, "sem_fine_kernel": sem_fine_kernel, "fine_se": False if no_fine_se else None}
    return {k: v for k, v in out.items() if v is not None}


def _cameras(text: str) -> list[str]:
    from occmodel.model.fusion import CHANNELS

    if text.strip().lower() == "all":
        return list(CHANNELS)
    names = [t.strip().upper() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in CHANNELS]
    if bad or not names:
        raise typer.BadParameter(f"unknown camera {', '.join(bad) or text!r}; expected 'all' or names from {', '.join(CHANNELS)}")
    return names


@app.command()
def train(
    out: Path = typer.Option(..., "--out", help="checkpoint to write: NAME.safetensors (+ NAME.json, NAME.state.pt)"),
    data: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    epochs: int = typer.Option(20, "--epochs", min=1),
    batch_size: int = typer.Option(2, "--batch-size", min=1),
    lr: float = typer.Option(1e-4, "--lr", help="Adam learning rate (cosine-annealed to 0)"),
    device: str = typer.Option("cpu", "--device"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT and its .state.pt, at the step it reached "
                                "(a finished run: nothing to do, exit 0)"),
    save_every: int = typer.Option(0, "--save-every", min=0, help="also write the resume state every N steps "
                                   "(0: every 5 minutes; under torchrun only at epoch ends)"),
    seed: int = typer.Option(0, "--seed"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                          help="torch CPU threads (1 is fastest when other jobs share the CPU)"),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="stop after the epoch that passes this"),
    limit_frames: Optional[int] = typer.Option(None, "--limit-frames", help="use only the first N frames (quick checks)"),
    loss: str = typer.Option("cb", "--loss", help="semantic loss: cb | ce | focal"),
    lam: float = typer.Option(0.5, "--lambda", help="weight of the semantic loss"),
    no_se: bool = typer.Option(False, "--no-se", help="ablation: no squeeze-excite blocks"),
    image_features: bool = typer.Option(False, "--image-features", help="append 2D CNN features to the input"),
    arch: str = typer.Option("paper", "--arch", help="named architecture (occmodel.model.network.ARCHS): paper (the "
                             "paper-shaped network) | fast (half the channels, a pointwise semantic U-Net at "
                             "stride 1; docs/speed-study.md); the flags below override its fields"),
    enc_channels: Optional[str] = typer.Option(None, "--enc-channels", help="completion U-Net channels, e.g. 16,32,64,128"),
    sem_channels: Optional[str] = typer.Option(None, "--sem-channels", help="semantic U-Net channels, e.g. 32,64,96,256"),
    dec_fine_kernel: Optional[int] = typer.Option(None, "--dec-fine-kernel", help="kernel (3 or 1) of the completion "
                                                  "decoder's stride-1 convolution"),
    sem_fine_kernel: Optional[int] = typer.Option(None, "--sem-fine-kernel", help="kernel (3 or 1) of the semantic "
                                                  "U-Net's stride-1 convolutions"),
    no_fine_se: bool = typer.Option(False, "--no-fine-se", help="no squeeze-excite after the finest upsampling"),
    cameras: str = typer.Option("all", "--cameras",
                                help="cameras that paint the LiDAR: 'all' (the six, the bundled model's input), CAM_FRONT "
                                     "(the paper's input) or a comma list"),
    sweeps: Optional[int] = typer.Option(None, "--sweeps", min=1, help="LiDAR sweeps per input: the keyframe and its previous N-1 "
                               "(3, chosen by the ablation in BENCHMARKS.md; the paper: 1)"),
) -> None:
    """Train the occupancy network (under torchrun: DistributedDataParallel, same command)."""
    from occmodel.model.fusion import SWEEPS_360
    from occmodel.model.network import ARCHS, ModelConfig
    from occmodel.model.train import TrainConfig, train as run_train

    if threads:
        import torch

        torch.set_num_threads(threads)
    try:
        if arch not in ARCHS:
            raise ValueError(f"unknown --arch {arch!r}; expected one of: {', '.join(ARCHS)}")
        shape = {**ARCHS[arch], **_channels(enc_channels=enc_channels, sem_channels=sem_channels),
                 **_fine(dec_fine_kernel, sem_fine_kernel, no_fine_se)}
        ds = _dataset(data, version, occ_root)
        cfg = TrainConfig(
            data=ds.dataroot, version=ds.version, occ_root=ds.occ.root, out=out, epochs=epochs, batch_size=batch_size, lr=lr, device=device, seed=seed,
            resume=resume, max_minutes=max_minutes, limit_frames=limit_frames, save_every=save_every,
            model=ModelConfig.for_input(_cameras(cameras), SWEEPS_360 if sweeps is None else sweeps, use_se=not no_se, loss=loss, lam=lam,
                                        image_features=image_features, **shape),
            command=shlex.join(["occmodel", *sys.argv[1:]]),
        )
        summary = run_train(cfg, console)
    except _errors() as e:
        _fail(e)
    if not summary.get("already_done"):
        console.print(f"wrote {out} ({summary['epochs_done']} epochs, {summary['duration_s'] / 60:.1f} min)")


@app.command("eval")
def eval_cmd(
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="default: the bundled checkpoint"),
    pred: Optional[list[Path]] = typer.Option(None, "--pred", help="score a folder of predictions instead of running a model "
                                              "(<dir>/<sample_token>.npz or <dir>/<scene>/<sample_token>/labels.npz); "
                                              "twice to compare A and B (A, B and B - A)"),
    pred_name: Optional[list[str]] = typer.Option(None, "--pred-name", help="a label for each --pred folder, in order "
                                                  "(default: the folder name)"),
    allow_missing: bool = typer.Option(False, "--allow-missing", help="with --pred: score the keyframes that have a prediction"),
    data: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    split: Split = opt.split(),
    region: Region = opt.region(),
    device: str = typer.Option("cpu", "--device"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the figures (and confusion) here"),
    limit: Optional[int] = typer.Option(None, "--limit", help="only the first N frames"),
    precision: Precision = opt.precision(),
    rayiou: bool = typer.Option(True, "--rayiou/--no-rayiou", help="also SparseOcc's RayIoU (ground-truth rays are cast once per dataset and cached)"),
    labels: Optional[Labels] = opt.labels(),
) -> None:
    """Evaluate a checkpoint or a prediction folder: per-class IoU (and what each class was taken for) + mIoU,
    completion IoU / precision / recall / F1, and RayIoU; on OpenOcc v2 RayIoU, mAVE and Occ Score. Two --pred
    folders: A, B and B - A."""
    from occmodel.pipeline.evaluate import evaluate, report_lines, tables, write_json
    from occmodel.runtime.console import print_markdown, print_table

    preds, names = list(pred or ()), list(pred_name or ())
    try:
        if preds and checkpoint is not None:
            raise ValueError("--pred and --checkpoint: give one (a folder of predictions, or a model to run)")
        if preds and precision != Precision.fp32:
            raise ValueError("--precision applies to a model that runs here; --pred scores files as they are")
        if json_out:  # before the work, not after scoring the whole split
            from occmodel.runtime.atomic import check_writable

            check_writable(json_out, f"--json {json_out}", create_parent=True, example="eval.json")
        if not preds and names:
            raise ValueError("--pred-name labels a --pred folder; give --pred DIR")
        d, dev = _ranks(device)
        ds = _dataset(data, version, occ_root, labels)
        if len(preds) == 2:
            from occmodel.predictions.sources import folder_sources

            sources = folder_sources(preds, names)  # both folders opened before either is scored
            shown = (sources[0].name, sources[1].name)
            results = [evaluate(ds, None, split, region, str(dev), limit, console=console, source=s,
                                allow_missing=allow_missing, rayiou=rayiou, labels=labels, ranks=d, progress=d.main)
                       for s in sources]
        else:
            results = [evaluate(ds, checkpoint, split, region, str(dev), limit, console=console,
                                pred=preds[0] if preds else None, allow_missing=allow_missing, precision=precision,
                                rayiou=rayiou, labels=labels, ranks=d, progress=d.main)]
    except _errors() as e:
        _fail(e)
    if not _main_rank(d):  # under torchrun: the first process prints and writes the split's figures
        return
    if len(results) == 2:
        from occmodel.pipeline import compare

        for t in compare.tables(*results, shown):
            print_table(console, t)
        for k, res in enumerate(results):
            for line in report_lines(res):
                console.print(f"{'AB'[k]}: {line}", highlight=False, markup=False)
    else:
        res = results[0]
        for t in tables(res):
            print_table(console, t)
        for line in report_lines(res):
            console.print(line)
        if "miou" in res:
            print_markdown(console, res["attribution"].markdown())
    if json_out:
        try:
            if len(results) == 2:
                from occmodel.pipeline import compare
                from occmodel.runtime.console import write_json as write_doc

                write_doc(compare.to_json(*results, shown), json_out)
            else:
                write_json(results[0], json_out)
        except _errors() as e:
            _fail(e)
        console.print(f"wrote {json_out}")


def _ranks(device: str):
    """Under ``torchrun`` (eval, predict): this process's ``Dist`` and device (each takes a share of the
    keyframes); else one process's, on ``device``."""
    from occmodel.pipeline.ranks import start

    return start(device)


def _main_rank(d) -> bool:
    """True for the one process that reports (the only one outside ``torchrun``); the process group
    is closed here."""
    from occmodel.pipeline.ranks import stop

    stop(d)
    return d.main


@app.command("predict")
def predict_cmd(
    out: Path = typer.Option(..., "--out", help="folder to write the predictions into (created; resumed if present)"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="default: the bundled checkpoint"),
    fmt: Layout = typer.Option(Layout.occ3d, "--format", help="occ3d (<out>/<sample_token>.npz) | per-scene (<out>/<scene>/<sample_token>/labels.npz)"),
    data: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    split: Split = opt.split(),
    device: str = typer.Option("cpu", "--device"),
    limit: Optional[int] = typer.Option(None, "--limit", help="only the first N frames"),
    precision: Precision = opt.precision(),
    labels: Optional[Labels] = opt.labels(help="label set to write: occ3d (the model's own classes) | "
                                         "openocc-v2 (mapped by name, Occ3D's 'others' as free; flow only from a model with a flow head)"),
) -> None:
    """Write the model's prediction for every keyframe of a split: one file each, atomic, resumable."""
    from occmodel.data.labelsets import OCC3D, label_set
    from occmodel.predictions.sources import load_model
    from occmodel.pipeline.write import check_out, write_split

    try:
        target = label_set(labels) or OCC3D
        check_out(out, fmt)  # before loading a model: a wrong --out fails at once
        d, dev = _ranks(device)
        ds = _dataset(data, version, occ_root)
        stats = write_split(ds, load_model(checkpoint, str(dev), precision=precision), split, out, fmt, limit,
                            console=console, labels=target, ranks=d, progress=d.main)
    except KeyboardInterrupt:
        # every file already there is whole (written under a temporary name, then renamed)
        err.print("interrupted; the predictions written so far are complete: run the same command to resume", soft_wrap=True)
        raise typer.Exit(130) from None
    except _errors() as e:
        _fail(e)
    if not _main_rank(d):
        return
    from occmodel.runtime.console import count

    console.print(f"wrote {count(stats.written, 'prediction')} to {out} ({stats.layout} layout), "
                  f"{stats.skipped_existing} already there, in {stats.seconds:.1f} s")


@app.command("submit")
def submit_cmd(
    pred: Optional[Path] = typer.Option(None, "--pred", help="prediction folder to turn into a submission "
                                        "(<dir>/<sample_token>.npz or <dir>/<scene>/<sample_token>/labels.npz, semantics + flow)"),
    out: Optional[Path] = typer.Option(None, "--out", help="the submission file to write (FILE.gz)"),
    check: Optional[Path] = typer.Option(None, "--check", help="validate a submission file made by any tool, and score "
                                         "it against the local ground truth where there is one"),
    data: Optional[Path] = opt.DataRoot,
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    split: Split = opt.split(),
    labels: Optional[Labels] = opt.labels(),
    limit: Optional[int] = typer.Option(None, "--limit", help="only the first N keyframes (quick checks; the track needs all)"),
    method: str = typer.Option("", "--method"),
    team: str = typer.Option("", "--team"),
    authors: str = typer.Option("", "--authors"),
    email: str = typer.Option("", "--email"),
    institution: str = typer.Option("", "--institution"),
    country: str = typer.Option("", "--country"),
) -> None:
    """The occupancy-and-flow track's submission file: write one from a prediction folder (per ray: class,
    distance, flow), or --check one before uploading it."""
    from occmodel.pipeline.evaluate import _fmt
    from occmodel.pipeline.submit import check_submission, write_submission

    try:
        if (check is None) == (pred is None):
            raise ValueError("give --pred DIR --out FILE.gz to write a submission, or --check FILE.gz to validate one")
        if pred is not None and out is None:
            raise ValueError("--pred needs --out FILE.gz: where to write the submission")
        ds = _dataset(data, version, occ_root, labels)
        if pred is not None:
            header = {"method": method, "team": team, "authors": authors, "e-mail": email,
                      "institution / company": institution, "country / region": country}
            got = write_submission(ds, pred, out, header, split, limit, say=lambda line: err.print(line, soft_wrap=True, markup=False))
            console.print(f"wrote {out}: {got['frames']} keyframes, {got['rays']:,} rays ({ds.occ.labels.title})")
            return
        got = check_submission(ds, check, split, limit)
    except _errors() as e:
        _fail(e)
    console.print(f"{check}: valid for the {got['frames']} {split} keyframes of {ds.shown_root} ({got['rays']:,} rays, "
                  f"{ds.occ.labels.title})" + (f"; {got['extra']} entries for other tokens ignored" if got["extra"] else ""))
    if got["rayiou"] is not None:
        mave = got["mave"]["mave"] if got["mave"] else None
        console.print(f"against the local ground truth ({got['scored']} keyframes): RayIoU {_fmt(got['rayiou']['mean'])}"
                      + ("" if not ds.occ.labels.has_flow else
                         f", mAVE {'-' if mave is None else f'{mave:.3f}'}, Occ Score {_fmt(got['occscore'])}"))
    else:
        console.print("no local ground truth for these keyframes: not scored")


def _threads(threads: Optional[int]) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


@bench_app.command("engine")
def bench_engine(
    device: str = typer.Option("cpu", "--device"),
    voxels: int = typer.Option(50_000, "--voxels", min=1),
    channels: int = typer.Option(32, "--channels", min=1),
    repeats: int = typer.Option(20, "--repeats", min=1),
    growth: bool = typer.Option(True, "--growth/--no-growth", help="also the subm 3x3x3 sweep 10k..200k voxels"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch CPU threads (default: torch's)"),
) -> None:
    """Per-layer sparse engine benchmark against the old per-offset loop and dense torch conv3d."""
    from occmodel.bench.engine import format_table, run_engine_bench

    _threads(threads)
    try:
        res = run_engine_bench(device=device, voxels=voxels, channels=channels, repeats=repeats, growth=growth)
    except _errors() as e:
        _fail(e)
    console.print(format_table(res), markup=False, highlight=False, soft_wrap=True)


@bench_app.command("model")
def bench_model(
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="default: the bundled checkpoint"),
    data: Optional[Path] = opt.dataroot("frames to time; default: the embedded synthetic set"),
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    device: Optional[str] = typer.Option(None, "--device", help="default: cpu, and cuda when available"),
    repeats: int = typer.Option(20, "--repeats", min=1),
    frames: int = typer.Option(6, "--frames", min=1, help="frames of the split to use (batch 6 repeats them)"),
    dense: bool = typer.Option(True, "--dense/--no-dense", help="also time the dense conv3d twin (slow)"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch CPU threads (default: torch's)"),
    bf16: bool = typer.Option(True, "--bf16/--no-bf16", help="also time --precision bf16, alternating with fp32"),
    baseline: Optional[str] = typer.Option(None, "--baseline", help="checkpoint to compare with in the same run (its "
                                           "whole frames alternate with these; ratios printed); default: the earlier "
                                           "bundled model kept for this (occmodel/checkpoints/baseline-360), or the "
                                           "bundled one while there is none; 'none': no baseline"),
) -> None:
    """Whole-model latency / peak memory: front-only and 360-degree input, old loop and dense baselines."""
    from occmodel.bench.model import default_baseline, format_report, run_model_bench

    _threads(threads)
    try:
        base = None if (baseline or "").lower() == "none" else (Path(baseline) if baseline else default_baseline())
        res = run_model_bench(_dataset(data, version, occ_root), checkpoint, devices=[device] if device else None, repeats=repeats,
                              dense=dense, frames=frames, console=console, bf16=bf16, baseline=base)
    except _errors() as e:
        _fail(e)
    console.print(format_report(res), markup=False, highlight=False, soft_wrap=True)


@bench_app.command("train")
def bench_train(
    data: Optional[Path] = opt.dataroot("frames to train on; default: the embedded synthetic set"),
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    device: str = typer.Option("cpu", "--device"),
    batch_size: int = typer.Option(8, "--batch-size", min=1),
    steps: int = typer.Option(4, "--steps", min=1, help="timed steps (after one warm-up step)"),
    workers: Optional[int] = typer.Option(None, "--workers", min=0, help="DataLoader workers (default: by device and cores)"),
    limit_frames: int = typer.Option(8, "--limit-frames", min=1, help="frames preprocessed for the bench"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch CPU threads (default: torch's)"),
) -> None:
    """Training steps per second at a batch (default 8) with occmodel train's data path."""
    from occmodel.bench.train import format_report, run_train_bench

    _threads(threads)
    try:
        res = run_train_bench(_dataset(data, version, occ_root), device, batch_size, steps, workers=workers, limit_frames=limit_frames)
    except _errors() as e:
        _fail(e)
    console.print(format_report(res), markup=False, highlight=False, soft_wrap=True)


@bench_app.command("scoring")
def bench_scoring(
    frames: int = typer.Option(6019, "--frames", min=1, help="keyframes to score (6019 = Occ3D-nuScenes val)"),
    fmt: Layout = typer.Option(Layout.occ3d, "--format", help="prediction layout: occ3d | per-scene"),
    data: Optional[Path] = opt.dataroot("source frames; default: the embedded synthetic set"),
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    tmp: Optional[Path] = typer.Option(None, "--tmp", help="where to build the bench dataset (default: the system temp folder)"),
    rayiou: bool = typer.Option(True, "--rayiou/--no-rayiou", help="also time RayIoU, cold and warm ray cache, and its per-ray baseline"),
    baseline_frames: int = typer.Option(300, "--baseline-frames", min=0, help="the first N keyframes also scored the way "
                                        "RayIoU was computed before (torch cast, origins per keyframe), cold and warm, "
                                        "for the same-run ratio (0: not)"),
) -> None:
    """Score a generated prediction folder at val size: voxels beyond reading the ground truth, then voxels + RayIoU."""
    from occmodel.bench.scoring import format_report, run_scoring_bench

    try:
        res = run_scoring_bench(_dataset(data, version, occ_root), frames, fmt, tmp, console=console, rays=rayiou, baseline_frames=baseline_frames)
    except _errors() as e:
        _fail(e)
    console.print(format_report(res), markup=False, highlight=False, soft_wrap=True)


@bench_app.command("gpu")
def bench_gpu(
    data: Optional[Path] = opt.dataroot("frames to time; default: the embedded synthetic set"),
    version: Optional[str] = opt.Version,
    occ_root: Optional[Path] = opt.OccRoot,
    repeats: int = typer.Option(30, "--repeats", min=1),
    report: Path = typer.Option(Path("bench-gpu-report.md"), "--report", help="the report file written (Markdown)"),
) -> None:
    """The GPU check (< 10 min on an H100): CUDA tests (a skip fails), engine, model and training benches on
    CUDA, two-process DDP on NCCL when two GPUs are there; one report file."""
    from occmodel.bench.gpu import run_gpu_check

    try:
        code = run_gpu_check(_dataset(data, version, occ_root), repeats, console, report=report)
    except _errors() as e:
        _fail(e)
    raise typer.Exit(code)


def main() -> None:
    from occmodel.runtime.terminate import install

    install()  # SIGTERM unwinds like Ctrl-C: temporary files are removed, children stopped
    app()


if __name__ == "__main__":
    main()

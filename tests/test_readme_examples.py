"""Every command of README's ```bash blocks runs as written on the embedded dataset, so an example cannot go stale.

A README line is an example for a reader, so a few rules make it runnable here, each as small as it can be:
- long work is cut short: at most 2 keyframes shown, recorded, rendered or exported, 2 frames scored or
  predicted, 1 epoch over 2 frames of training, a 1 x 2 synthetic dataset;
- what would open a viewer or a server runs headless: the native and web viewer record to a file instead
  (the web viewer serves that very recording), and the Viser page is started on a free port and stopped
  once it serves;
- placeholders get real values: `<sample token>` a val keyframe, `LABELS.npz` an Occ3D labels file,
  `/data/nuscenes` and `/data/occ3d` a small synthetic dataset in the nuScenes + Occ3D layout, `/data/openocc`
  the same with OpenOcc v2 ground truth (flow included), `my.safetensors` and `model.safetensors` the bundled
  checkpoint (until an example trains one), `preds/`, `a/` and `b/` prediction folders (the val split's ground
  truth, as the README's Python snippet writes them), `oo-preds/` the OpenOcc set's val ground truth with its flow;
- `x|y` runs `x`, `[--opt]` runs with `--opt`; `cmd a | b | c` lists subcommands, each checked with --help, as
  is every benchmark (minutes each, BENCHMARKS.md's job).
Quickstart's two lines are the install and the whole suite: CI runs those itself."""

from __future__ import annotations

import re
import shlex
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import ENV, REPO, run_cli, start_cli
from openocc_util import openocc_copy

pytestmark = pytest.mark.slow

README = REPO / "README.md"
PROGRAMS = ("occviz", "occmodel")


def bash_commands(text: str) -> list[str]:
    """The commands of every ```bash block: comments dropped, continuation lines joined, `&&` split."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            if line and not line.startswith("#"):
                out += [part.strip() for part in line.split("&&")]
    return out


def _alternatives(words: list[str]) -> list[list[str]]:
    """`occviz bench voxels LABELS.npz | scene | tables` -> one argument list per subcommand."""
    if "|" not in words:
        return [words]
    i = words.index("|")
    head, rest = words[:i], words[i:]
    subs = [w for w in rest if w != "|"]
    return [head] + [head[:2] + [s] for s in subs]


def runnable(cmd: str, place: dict) -> tuple[str, list[list[str]]] | None:
    """(how it runs: 'run' | 'help' | 'serve', argument lists after the program) of a README command, or None
    for a command that is not one of the two programs (the Quickstart's install and test lines)."""
    for name, value in place.items():  # placeholders first: `<sample token>` is one argument
        cmd = cmd.replace(name, shlex.quote(value))
    words = shlex.split(cmd)
    while words and re.match(r"^[A-Z_]+=", words[0]):  # OMP_NUM_THREADS=1 occmodel ...
        words = words[1:]
    if not words or Path(words[0]).name not in PROGRAMS:
        return None
    words[0] = Path(words[0]).name
    words = [w.strip("[]") for w in words]  # [--allow-missing]: run with it
    words = [w.split("|")[0] if "|" in w and w != "|" else w for w in words]  # --format occ3d|per-scene: the first
    if len(words) > 1 and words[1] == "bench":
        return "help", [w[:3] + ["--help"] for w in _alternatives(words)]
    if "|" in words:
        return "help", [w + ["--help"] for w in _alternatives(words)]
    prog, sub = words[0], words[1] if len(words) > 1 else None

    def opt(name: str, value: str) -> None:
        if name in words:
            words[words.index(name) + 1] = value
        else:
            words.extend([name, value])

    if prog == "occviz" and sub in ("scene", "export", "render") and "--frame" not in words:
        opt("--frames", "2")
    if prog == "occviz" and sub == "scene":
        if "--backend" in words and words[words.index("--backend") + 1] == "viser":
            opt("--port", "0")
            return "serve", [words]
        if "--web" in words:
            words.remove("--web")
        if "--save" not in words:
            words += ["--save", "scene-example.rrd"]
    if prog == "occviz" and sub == "session":
        from occviz.sessions import load_session

        worst = load_session(REPO / words[2]).worst is not None  # a worst-N session is cut by --top, a scene list by --frames
        words += ["--top", "2"] if worst else ["--frames", "2"]
    if prog == "occviz" and sub == "synth":
        opt("--scenes", "1")
        opt("--frames", "2")
    if prog == "occviz" and sub == "worst":
        opt("--top", "2")
    if prog == "occmodel" and sub in ("eval", "predict"):
        opt("--limit", "2")
    if prog == "occmodel" and sub == "train":
        opt("--epochs", "1")
        opt("--limit-frames", "2")
        opt("--max-minutes", "5")
    return "run", [words]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, small_dataset):
    """A folder to run the examples in, with what their placeholders name."""
    from occmodel.data.cache import embedded_dataroot
    from occmodel.data.nuscenes import NuScenes

    work = tmp_path_factory.mktemp("readme")
    ds = NuScenes(embedded_dataroot())
    val = [t for s in ds.split_scenes("val") for t in ds.sample_tokens(s)]
    for folder in ("preds", "a", "b"):
        (work / folder).mkdir()
        for t in val:
            labels = ds.occ.load(ds.resolve(t)[0].name, t).semantics
            np.savez_compressed(work / folder / f"{t}.npz", semantics=labels.astype(np.uint8))
    ckpt = REPO / "occmodel" / "checkpoints"
    for name in ("my", "model"):
        shutil.copy(ckpt / "default.safetensors", work / f"{name}.safetensors")
        shutil.copy(ckpt / "default.json", work / f"{name}.json")
    shutil.copytree(REPO / "sessions", work / "sessions")
    scene0 = ds.scenes[0].name
    labels = ds.occ.path(scene0, ds.sample_tokens(scene0)[0])
    openocc = openocc_copy(small_dataset, work / "openocc")
    oo = NuScenes(openocc)
    (work / "oo-preds").mkdir()
    for s in oo.split_scenes("val"):
        for t in oo.sample_tokens(s):
            gt = oo.occ.load(s, t)
            np.savez_compressed(work / "oo-preds" / f"{t}.npz", semantics=gt.semantics, flow=gt.flow)
    place = {"<sample token>": val[0], "LABELS.npz": str(labels), "/data/nuscenes": str(small_dataset),
             "/data/occ3d": str(small_dataset), "/data/openocc": str(openocc)}
    return work, place


def _serve_then_stop(args: list[str], cwd: Path, timeout: float = 300) -> tuple[int, str]:
    """Start a server, wait until it says where it serves, then stop it as Ctrl-C would (SIGINT)."""
    import threading

    proc = start_cli(args[0], *args[1:], cwd=cwd, env={**ENV, "PYTHONUNBUFFERED": "1"})
    watchdog = threading.Timer(timeout, proc.kill)  # a server that never says where it serves fails, not hangs
    watchdog.start()
    seen = []
    try:
        for line in proc.stdout:
            seen.append(line)
            if "http://" in line:
                break
    finally:
        watchdog.cancel()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    text = "".join(seen)
    return (0 if "http://" in text else 1), text


def test_every_readme_command_runs(workdir):
    work, place = workdir
    ran, failed = [], []
    for cmd in bash_commands(README.read_text()):
        how = runnable(cmd, place)
        if how is None:
            continue
        kind, arglists = how
        for args in arglists:
            if kind == "serve":
                code, text = _serve_then_stop(args, work)
            else:
                r = run_cli(args[0], *args[1:], cwd=work, timeout=900)
                code, text = r.returncode, r.stdout + r.stderr
            ran.append(cmd)
            if code != 0:
                failed.append(f"{cmd}\n  ran as: {shlex.join(args)}\n  exit {code}: {text.strip()[-600:]}")
    assert len(ran) >= 25
    assert not failed, "\n\n".join(failed)


def test_readme_comparison_example_shows_a_val_scene():
    # `occmodel predict --split val` writes the val split: the scene the README then opens must be one of it
    from occmodel.data.cache import embedded_dataroot
    from occmodel.data.nuscenes import NuScenes

    val = set(NuScenes(embedded_dataroot()).split_scenes("val"))
    for cmd in bash_commands(README.read_text()):
        words = shlex.split(cmd)
        if words[:2] == ["occviz", "scene"] and "--pred" in words and len(words) > 2 and words[2].startswith("scene-"):
            assert words[2] in val, cmd

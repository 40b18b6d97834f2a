"""Outputs: written whole or not at all, with a plain file's permissions, never outside the folder
the user chose, and an unwritable output refused in one line before the work starts."""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from occmodel.runtime import atomic
from occmodel.runtime.errors import DataError
from conftest import run_cli, start_cli

ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
ENV.update(OMP_NUM_THREADS="1", COLUMNS="200")
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False
AS_ROOT = "runs as root, for whom a read-only mode does not stop writes (the variant under a regular file covers it)"


def one_line_exit_2(r: subprocess.CompletedProcess, *needles: str) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.name.startswith(".") or p.name.endswith(atomic.PARTIAL))


@pytest.fixture()
def read_only_dir(tmp_path):
    if ROOT:
        pytest.skip(AS_ROOT)
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    yield d
    d.chmod(0o755)


@pytest.fixture()
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def plain_open_mode(folder: Path) -> int:
    """The oracle: the mode a plain open() gives a new file under the current umask."""
    p = folder / "plain-open-oracle"
    with open(p, "w"):
        pass
    mode = stat.S_IMODE(p.stat().st_mode)
    p.unlink()
    return mode


# --- the helper ----------------------------------------------------------------------------------------
def test_a_failed_write_leaves_no_file_and_the_old_target_unchanged(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full halfway")
    assert target.read_text() == "old"
    assert leftovers(tmp_path) == []
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_path(tmp_path / "new.json") as tmp:
            tmp.write_text("half")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_every_writer_gives_a_plain_files_permissions(tmp_path, umask_027):
    import torch

    from occmodel.model import checkpoint as ckpt
    from occmodel.data.synth.tables import atomic_write
    from occmodel.pipeline.evaluate import write_json
    from occmodel.model.network import ModelConfig, OccupancyNet

    want = plain_open_mode(tmp_path)
    assert want == 0o640
    w = ckpt.save(tmp_path / "m.safetensors", OccupancyNet(ModelConfig(enc_channels=[8, 16], sem_channels=[8, 16])))
    write_json({"confusion": np.zeros((2, 2)), "x": float("nan")}, tmp_path / "e.json")
    atomic_write(tmp_path / "t.json", b"[]")
    atomic.write_with(tmp_path / "s.pt", lambda p: torch.save({"epoch": 1}, p))
    from occviz.system.outputs import atomic_output

    with atomic_output(tmp_path / "r.rrd") as tmp:
        tmp.write_bytes(b"rrd")
    for p in (w, w.with_suffix(".json"), tmp_path / "e.json", tmp_path / "t.json", tmp_path / "s.pt", tmp_path / "r.rrd"):
        assert stat.S_IMODE(p.stat().st_mode) == want, p.name
    assert leftovers(tmp_path) == []


def test_preflight_refuses_paths_under_a_file(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DataError, match="afile is a file, not a folder"):
        atomic.check_writable(tmp_path / "afile" / "deeper" / "x.json", create_parent=True)
    with pytest.raises(DataError, match="is a file"):
        atomic.ensure_dir(tmp_path / "afile")
    with pytest.raises(DataError, match="is a file, not a folder"):
        atomic.ensure_dir(tmp_path / "afile" / "sub")


def test_preflight_refuses_a_read_only_folder(read_only_dir):
    with pytest.raises(DataError, match="not writable"):
        atomic.check_writable(read_only_dir / "x.json")
    with pytest.raises(DataError, match="cannot create the folder"):
        atomic.ensure_dir(read_only_dir / "sub")


# --- recordings ------------------------------------------------------------------------------------------
def _copy(dataset: Path, tmp_path: Path) -> Path:
    root = tmp_path / "data"
    shutil.copytree(dataset, root)
    return root


def _keyframe_lidar_files(root: Path, scene_index: int = 0) -> list[Path]:
    """The scene's keyframe LIDAR_TOP files in time order, read from the tables by hand."""
    v = root / "v1.0-mini"
    scene = json.loads((v / "scene.json").read_text())[scene_index]
    samples = {s["token"]: s for s in json.loads((v / "sample.json").read_text())}
    sensors = {s["token"]: s["channel"] for s in json.loads((v / "sensor.json").read_text())}
    calib = {c["token"]: sensors[c["sensor_token"]] for c in json.loads((v / "calibrated_sensor.json").read_text())}
    lidar = {d["sample_token"]: d["filename"] for d in json.loads((v / "sample_data.json").read_text())
             if d["is_key_frame"] and calib[d["calibrated_sensor_token"]] == "LIDAR_TOP"}
    out, tok = [], scene["first_sample_token"]
    while tok:
        out.append(root / lidar[tok])
        tok = samples[tok]["next"]
    return out


def test_a_failure_in_the_middle_of_a_recording_leaves_the_old_file(small_dataset, tmp_path):
    root = _copy(small_dataset, tmp_path)
    second = _keyframe_lidar_files(root)[1]
    second.write_bytes(second.read_bytes()[:-7])  # truncated: the reader refuses it at frame 2 of 3
    out = tmp_path / "out"
    out.mkdir()
    target = out / "scene.rrd"
    target.write_bytes(b"the recording from yesterday")
    r = run_cli("occviz", "scene", "--dataroot", root, "--no-model", "--save", target)
    one_line_exit_2(r, second.name)
    assert target.read_bytes() == b"the recording from yesterday"
    assert sorted(p.name for p in out.iterdir()) == ["scene.rrd"]


def test_sigterm_during_an_export_leaves_no_partial_file(small_dataset, tmp_path):
    out = tmp_path / "out"
    proc = start_cli("occviz", "export", "--dataroot", small_dataset, "--out", out, env=ENV, stdout=subprocess.DEVNULL,
                     stderr=subprocess.PIPE)
    deadline, seen = time.monotonic() + 300, None
    try:
        while time.monotonic() < deadline and proc.poll() is None and seen is None:
            seen = next((p for p in out.glob(f".*{atomic.PARTIAL}")), None) if out.is_dir() else None
            time.sleep(0.01)
        if seen is None:
            pytest.skip("the export finished before a temporary file could be caught")
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 128 + signal.SIGTERM, proc.stderr.read()
    assert "Traceback" not in proc.stderr.read()
    assert leftovers(out) == [], "SIGTERM left a temporary file"
    written = {p.name for p in out.iterdir()}
    assert written <= {"scene-0001.rrd", "scene-0002.rrd"}


def test_dropped_lidar_points_are_shown(small_dataset, tmp_path):
    root = _copy(small_dataset, tmp_path)
    first = _keyframe_lidar_files(root)[0]
    pts = np.fromfile(first, dtype="<f4").reshape(-1, 5).copy()
    pts[[3, 10, 11], 0] = np.nan
    pts[20, 2] = np.inf
    pts.tofile(first)
    want = int((~np.isfinite(pts).all(axis=1)).sum())  # counted here, independently of the reader
    assert want == 4
    r = run_cli("occviz", "scene", "--dataroot", root, "--no-model", "--frames", 1, "--save", tmp_path / "a.rrd")
    assert r.returncode == 0, r.stderr
    assert f"{want} non-finite LiDAR points dropped" in r.stdout, r.stdout
    r = run_cli("occviz", "scene", "--dataroot", small_dataset, "--no-model", "--frames", 1, "--save", tmp_path / "b.rrd")
    assert r.returncode == 0 and "non-finite" not in r.stdout, r.stdout


# --- unwritable outputs: one line, exit 2, before the work -------------------------------------------------
def test_export_out_under_a_file(small_dataset, tmp_path):
    (tmp_path / "afile").write_text("x")
    one_line_exit_2(run_cli("occviz", "export", "--dataroot", small_dataset, "--no-model", "--out", tmp_path / "afile" / "rec"),
                    "afile is a file")


def test_export_out_under_a_read_only_parent(small_dataset, read_only_dir):
    one_line_exit_2(run_cli("occviz", "export", "--dataroot", small_dataset, "--no-model", "--out", read_only_dir / "rec"),
                    "cannot create the folder")


def test_scene_without_save_where_recordings_cannot_be_made(small_dataset, tmp_path):
    (tmp_path / "recordings").write_text("a file where the folder would go")
    one_line_exit_2(run_cli("occviz", "scene", "--dataroot", small_dataset, "--no-model", "--frames", 1, cwd=tmp_path),
                    "recordings")
    assert (tmp_path / "recordings").read_text() == "a file where the folder would go"


def test_scene_without_save_in_a_read_only_working_directory(small_dataset, read_only_dir):
    one_line_exit_2(run_cli("occviz", "scene", "--dataroot", small_dataset, "--no-model", "--frames", 1, cwd=read_only_dir),
                    "recordings")


def _session(tmp_path: Path, dataset: Path, out_dir: str, name: str = "review") -> Path:
    p = tmp_path / "s.toml"
    p.write_text(f'name = {json.dumps(name)}\n[data]\nsource = "folder"\ndataroot = {json.dumps(str(dataset))}\n'
                 f'[select]\nscenes = "first"\nframes = 1\n[model]\nenabled = false\n[view]\nbackend = "rerun"\n'
                 f'[output]\ndir = {json.dumps(out_dir)}\n')
    return p


def test_session_output_dir_that_is_a_file(small_dataset, tmp_path):
    (tmp_path / "afile").write_text("x")
    one_line_exit_2(run_cli("occviz", "session", _session(tmp_path, small_dataset, str(tmp_path / "afile"))), "output.dir", "is a file")


def test_session_output_dir_read_only(small_dataset, tmp_path, read_only_dir):
    one_line_exit_2(run_cli("occviz", "session", _session(tmp_path, small_dataset, str(read_only_dir))), "not writable")


def test_eval_json_unwritable_is_refused_before_scoring(small_dataset, tmp_path):
    (tmp_path / "afile").write_text("x")
    r = run_cli("occmodel", "eval", "--data", small_dataset, "--json", tmp_path / "afile" / "x.json")
    one_line_exit_2(r, "--json", "afile is a file")
    assert "frames scored" not in r.stdout


def test_train_out_unwritable_is_refused_before_preprocessing(small_dataset, tmp_path):
    (tmp_path / "afile").write_text("x")
    r = run_cli("occmodel", "train", "--data", small_dataset, "--out", tmp_path / "afile" / "m.safetensors", "--epochs", 1)
    one_line_exit_2(r, "--out", "afile is a file")
    assert "training frames" not in r.stdout


def test_train_out_existing_folder_writes_nothing_beside_it(small_dataset, tmp_path):
    (tmp_path / "ckpt").mkdir()
    before = sorted(p.name for p in tmp_path.iterdir())
    one_line_exit_2(run_cli("occmodel", "train", "--data", small_dataset, "--out", tmp_path / "ckpt", "--epochs", 1),
                    "is a folder", "model.safetensors")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert list((tmp_path / "ckpt").iterdir()) == []

"""A full disk on every writer: the child may write no file past a size (RLIMIT_FSIZE, as ``ulimit -f``;
SIGXFSZ ignored, so the write fails with EFBIG as a full disk fails with ENOSPC). Each output ends in one
line naming it as the user gave it, exit 2, no partial file, and what was there before unchanged; a cache
that cannot be written is said once and the run goes on to the same figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import ENV, run_cli
from faultutil import run_disk_limited
from test_robust_outputs import leftovers, one_line_exit_2

FULL = "cannot be written"


def unchanged_and_tidy(folder: Path, before: dict[str, bytes]) -> None:
    assert leftovers(folder) == [], "a partial file is left"
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before, "an earlier output changed"


def test_a_recording_on_a_full_disk(small_dataset, tmp_path):
    (tmp_path / "x.rrd").write_bytes(b"an earlier recording")
    before = {"x.rrd": b"an earlier recording"}
    r = run_disk_limited(512 << 10, "occviz", "scene", "--dataroot", small_dataset, "--no-model", "--frames", 2,
                         "--save", "x.rrd", cwd=tmp_path)
    one_line_exit_2(r, "x.rrd:", FULL, "File too large")
    assert str(tmp_path) not in r.stderr, "the output is named as the user gave it"
    unchanged_and_tidy(tmp_path, before)


@pytest.mark.slow
def test_export_on_a_full_disk(small_dataset, tmp_path):
    out = tmp_path / "recs"
    out.mkdir()
    (out / "keep.rrd").write_bytes(b"earlier")
    r = run_disk_limited(512 << 10, "occviz", "export", "--dataroot", small_dataset, "--no-model", "--frames", 1,
                         "--out", "recs", cwd=tmp_path)
    one_line_exit_2(r, "recs/", FULL)
    unchanged_and_tidy(out, {"keep.rrd": b"earlier"})


@pytest.mark.slow
def test_a_picture_on_a_full_disk(small_dataset, tmp_path):
    r = run_disk_limited(64 << 10, "occviz", "render", "--dataroot", small_dataset, "--no-model", "--frame", 0,
                         "--size", "1280x720", "--out", "frame.png", cwd=tmp_path)
    one_line_exit_2(r, "frame.png", FULL)
    unchanged_and_tidy(tmp_path, {})


@pytest.mark.slow
def test_a_video_on_a_full_disk(small_dataset, tmp_path):
    (tmp_path / "v.mp4").write_bytes(b"an earlier video")
    r = run_disk_limited(128 << 10, "occviz", "render", "--dataroot", small_dataset, "--no-model", "--frames", 2,
                         "--size", "1280x720", "--out", "v.mp4", cwd=tmp_path)
    one_line_exit_2(r, "v.mp4", FULL)  # the encoder is a child: killed by SIGXFSZ at the limit, said the same way
    unchanged_and_tidy(tmp_path, {"v.mp4": b"an earlier video"})


def test_predictions_on_a_full_disk(small_dataset, tiny_checkpoint, tmp_path):
    r = run_disk_limited(2 << 10, "occmodel", "predict", "--data", small_dataset, "--checkpoint", tiny_checkpoint,
                         "--split", "train", "--limit", 1, "--out", "preds", cwd=tmp_path)
    one_line_exit_2(r, "preds/", FULL)
    assert leftovers(tmp_path) == []


@pytest.mark.slow
def test_a_checkpoint_on_a_full_disk(small_dataset, tmp_path):
    (tmp_path / "m.json").write_text("{}")
    r = run_disk_limited(64 << 10, "occmodel", "train", "--data", small_dataset, "--out", "m.safetensors",
                         "--epochs", 1, "--limit-frames", 1, "--enc-channels", "8,16,16", "--sem-channels", "8,16,32",
                         "--cameras", "CAM_FRONT", "--sweeps", 1, cwd=tmp_path)
    one_line_exit_2(r, "--out m.safetensors", FULL)
    unchanged_and_tidy(tmp_path, {"m.json": b"{}"})


def test_a_cache_that_cannot_be_written_is_said_once_and_the_figures_are_the_same(small_dataset, tiny_checkpoint,
                                                                                    tmp_path):
    args = ("eval", "--data", small_dataset, "--checkpoint", tiny_checkpoint, "--split", "train", "--limit", 2)
    env_full = {**ENV, "XDG_CACHE_HOME": str(tmp_path / "full-cache")}
    env_clean = {**env_full, "XDG_CACHE_HOME": str(tmp_path / "clean-cache")}
    clean = run_cli("occmodel", *args, "--json", tmp_path / "clean.json", env=env_clean)
    assert clean.returncode == 0, clean.stderr
    # a ray file is 5 bytes x 14,040 rays x the scene's 3 origins, 210 KB: none fits under 96 KB, the JSON does
    r = run_disk_limited(96 << 10, "occmodel", *args, "--json", tmp_path / "full.json", env=env_full)
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if "cache" in ln and "cannot be written" in ln]
    assert len(warnings) == 1 and "going on without it" in warnings[0], r.stderr
    assert "Traceback" not in r.stderr
    rays = tmp_path / "full-cache" / "occviz" / "rays"
    assert not rays.is_dir() or list(rays.iterdir()) == []
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("clean", "full"))
    assert a["rayiou"] == b["rayiou"] and a["confusion"] == b["confusion"]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here (the device whose writes fail with ENOSPC)")
def test_a_write_that_finds_the_disk_full_is_one_line_and_leaves_nothing(tmp_path):
    from occmodel.runtime import atomic
    from occmodel.runtime.errors import DataError

    (tmp_path / "out.bin").write_bytes(b"before")

    def write(_tmp):
        with open("/dev/full", "wb") as f:  # the kernel's own ENOSPC
            f.write(b"x")
            f.flush()

    with pytest.raises(DataError) as e:
        atomic.write_with(tmp_path / "out.bin", write, "out.bin")
    assert str(e.value).startswith("out.bin: cannot be written, the disk is full (No space left on device)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"] and (tmp_path / "out.bin").read_bytes() == b"before"

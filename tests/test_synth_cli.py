"""`occviz synth` on bad input: one line, exit 2, nothing written (the output folder is the user's)."""

from __future__ import annotations

from conftest import run_cli


def _synth(*args):
    return run_cli("occviz", "synth", *args, timeout=120)


def test_a_folder_that_is_not_empty_is_refused_and_left_alone(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    r = _synth("--out", str(tmp_path), "--scenes", "1", "--frames", "1")
    assert r.returncode == 2 and "not empty" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_a_file_in_the_way_is_refused(tmp_path):
    f = tmp_path / "x"
    f.write_text("")
    r = _synth("--out", str(f), "--scenes", "1", "--frames", "1")
    assert r.returncode == 2 and "not a folder" in r.stderr and "Traceback" not in r.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["x"]


def test_bad_counts_are_refused_before_anything_is_written(tmp_path):
    for args in (("--scenes", "0"), ("--frames", "-1"), ("--seed", "-3")):
        r = _synth("--out", str(tmp_path / "new"), *args)
        assert r.returncode == 2 and "Traceback" not in r.stderr, args
    assert list(tmp_path.iterdir()) == []

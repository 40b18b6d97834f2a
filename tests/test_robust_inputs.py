"""Bad checkpoints, state files, devices and names from data: one line and exit 2, nothing run that
the data asks for, nothing written outside the folder the user chose."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from occmodel.model import checkpoint as ckpt
from occmodel.runtime.errors import DataError
from occmodel.model.network import ModelConfig, OccupancyNet
from conftest import run_cli
from test_robust_outputs import one_line_exit_2

TINY = dict(enc_channels=[8, 16, 16], sem_channels=[8, 16, 32])
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA; the case is a machine without it")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return ckpt.save(tmp_path_factory.mktemp("ck") / "tiny.safetensors", OccupancyNet(ModelConfig(**TINY)), np.ones(18))


# --- checkpoints -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("config", [[1, 2], "a string", None], ids=["list", "string", "null"])
def test_checkpoint_json_that_is_not_an_object(tiny, tmp_path, small_dataset, config):
    w = tmp_path / "bad.safetensors"
    shutil.copy(tiny, w)
    w.with_suffix(".json").write_text(json.dumps(config))
    one_line_exit_2(run_cli("occmodel", "eval", "--checkpoint", w, "--data", small_dataset), "bad.json", "not an occmodel checkpoint")


def test_checkpoint_json_without_model(tiny, tmp_path, small_dataset):
    w = tmp_path / "nomodel.safetensors"
    shutil.copy(tiny, w)
    meta = json.loads(tiny.with_suffix(".json").read_text())
    del meta["model"]
    w.with_suffix(".json").write_text(json.dumps(meta))
    one_line_exit_2(run_cli("occviz", "scene", "--dataroot", small_dataset, "--checkpoint", w, "--save", tmp_path / "x.rrd"),
                    "nomodel.json", "'model' is missing")
    assert not (tmp_path / "x.rrd").exists()


# --- devices --------------------------------------------------------------------------------------------------
@NO_CUDA
def test_cuda_without_cuda_is_one_line_listing_what_there_is(small_dataset, tmp_path):
    for r in (run_cli("occviz", "scene", "--dataroot", small_dataset, "--device", "cuda", "--save", tmp_path / "x.rrd"),
              run_cli("occmodel", "eval", "--data", small_dataset, "--device", "cuda"),
              run_cli("occmodel", "train", "--data", small_dataset, "--device", "cuda", "--out", tmp_path / "m.safetensors")):
        one_line_exit_2(r, "--device cuda", "CUDA is not available", "this machine has cpu")
        assert "training frames" not in r.stdout  # train: refused before preprocessing
    assert list(tmp_path.iterdir()) == []


def test_unknown_device_name_is_one_line(small_dataset, tmp_path):
    line = one_line_exit_2(run_cli("occmodel", "eval", "--data", small_dataset, "--device", "gpu0"), "--device gpu0", "this machine has cpu")
    if torch.cuda.is_available():
        assert "cuda:0" in line


def test_device_check_accepts_what_the_machine_has():
    from occmodel.runtime.device import check_device

    assert check_device("cpu") == torch.device("cpu")
    if torch.cuda.is_available():
        assert check_device(f"cuda:{torch.cuda.device_count() - 1}").type == "cuda"
        with pytest.raises(DataError, match="no such GPU"):
            check_device(f"cuda:{torch.cuda.device_count()}")


# --- resuming from a bad state file -----------------------------------------------------------------------------
class RunsCode:
    """A pickle that, loaded without weights_only, would create a file: proof that it ran."""

    marker: Path

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _resume(data: Path, out: Path):
    from occmodel.model.train import TrainConfig, train

    cfg = TrainConfig(data=data, out=out, epochs=2, resume=True, limit_frames=2, progress=False, model=ModelConfig(**TINY))
    return train(cfg)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "pickled", "pickled-in-zip", "not-a-state"])
def test_resume_from_a_bad_state_file(tiny, small_dataset, tmp_path, damage):
    from occmodel.model.train import state_path

    out = tmp_path / "m.safetensors"
    for src in ckpt.paths(tiny):
        shutil.copy(src, out.with_suffix(src.suffix))
    sp = state_path(out)
    marker = tmp_path / "code-ran"
    if damage == "garbage":
        sp.write_bytes(bytes(range(256)) * 4)
    elif damage == "truncated":
        torch.save({"epoch": 1, "optimizer": {"state": {0: {"exp_avg": torch.ones(1000)}}, "param_groups": []},
                    "scheduler": {}}, sp)
        sp.write_bytes(sp.read_bytes()[: sp.stat().st_size // 2])
    elif damage == "pickled":
        payload = RunsCode()
        payload.marker = marker
        with open(sp, "wb") as f:
            pickle.dump({"epoch": 1, "optimizer": payload, "scheduler": {}}, f)
    elif damage == "pickled-in-zip":
        payload = RunsCode()
        payload.marker = marker
        torch.save({"epoch": 1, "optimizer": payload, "scheduler": {}}, sp)  # torch's own format, a code reference inside
    else:
        torch.save([1, 2, 3], sp)
    with pytest.raises(DataError, match=f"--resume: .*{sp.name}") as e:
        _resume(small_dataset, out)
    assert "\n" not in str(e.value)
    assert not marker.exists(), "loading the state file ran code from it"
    if damage.startswith("pickled"):
        assert "could run code" in str(e.value)


def test_resume_error_is_one_line_from_the_cli(tiny, small_dataset, tmp_path):
    from occmodel.model.train import state_path

    out = tmp_path / "m.safetensors"
    for src in ckpt.paths(tiny):
        shutil.copy(src, out.with_suffix(src.suffix))
    state_path(out).write_bytes(b"\x80\x04corrupt")
    one_line_exit_2(run_cli("occmodel", "train", "--data", small_dataset, "--out", out, "--resume", "--epochs", 2,
                        "--limit-frames", 2, "--enc-channels", "8,16,16", "--sem-channels", "8,16,32",
                        "--cameras", "CAM_FRONT", "--sweeps", 1),  # the tiny model's input setting
                    "--resume", "m.state.pt", "cannot be read")
    # resumed with another input setting (the CLI's six-camera default): the line says what to pass
    one_line_exit_2(run_cli("occmodel", "train", "--data", small_dataset, "--out", out, "--resume", "--epochs", 2,
                        "--limit-frames", 2, "--enc-channels", "8,16,16", "--sem-channels", "8,16,32"),
                    "--resume", "in_channels", "--cameras")


# --- names from data are not paths -----------------------------------------------------------------------------
def _rename_scene(dataset: Path, tmp_path: Path, name: str) -> Path:
    root = tmp_path / "data"
    shutil.copytree(dataset, root)
    scenes = root / "v1.0-mini" / "scene.json"
    rows = json.loads(scenes.read_text())
    rows[0]["name"] = name
    scenes.write_text(json.dumps(rows))
    return root


@pytest.mark.parametrize("name", ["../escaped", "../../escaped", "/tmp/escaped", "sub/escaped", "..", "a\\..\\escaped"])
def test_export_refuses_a_scene_name_that_leaves_the_folder(small_dataset, tmp_path, name):
    root = _rename_scene(small_dataset, tmp_path, name)
    out = tmp_path / "a" / "b" / "out"
    r = run_cli("occviz", "export", "--dataroot", root, "--no-model", "--frames", 1, "--out", out)
    one_line_exit_2(r, "scene.json scene", "not a plain file name")
    written = [p for p in tmp_path.rglob("*.rrd")] + [p for p in Path("/tmp").glob("escaped*")]
    assert written == [], written  # nothing anywhere: not even the well-named second scene (checked first)


def test_awkward_scene_names_become_plain_file_names_inside_the_folder(small_dataset, tmp_path):
    root = _rename_scene(small_dataset, tmp_path, ".hidden night: cam*1?")
    out = tmp_path / "out"
    r = run_cli("occviz", "export", "--dataroot", root, "--no-model", "--frames", 1, "--out", out)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["hidden_night__cam_1_.rrd", "scene-0002.rrd"]


def test_scene_recordings_folder_refuses_a_traversing_name(small_dataset, tmp_path):
    root = _rename_scene(small_dataset, tmp_path, "../../outside")
    work = tmp_path / "work"
    work.mkdir()
    one_line_exit_2(run_cli("occviz", "scene", "--dataroot", root, "--no-model", "--frames", 1, cwd=work), "not a plain file name")
    assert list(tmp_path.rglob("*.rrd")) == []


def test_session_name_is_not_a_path(small_dataset, tmp_path):
    from occviz.sessions import parse_session, run_session
    from occmodel.data.nuscenes import NuScenes

    token = NuScenes(small_dataset).sample_tokens(NuScenes(small_dataset).scenes[0].token)[0]
    text = (f'name = "../../escaped"\n[data]\nsource = "folder"\ndataroot = {json.dumps(str(small_dataset))}\n'
            f'[select]\nsamples = ["{token}"]\n[model]\nenabled = false\n[view]\nbackend = "rerun"\n'
            f'[output]\ndir = {json.dumps(str(tmp_path / "out"))}\n')
    with pytest.raises(DataError, match="session name"):
        run_session(parse_session(text, "s.toml"))
    assert list(tmp_path.rglob("*.rrd")) == []


def test_safe_stem_by_hand():
    from occviz.system.safe_paths import output_file, safe_stem

    assert safe_stem("scene-0061") == "scene-0061"
    assert safe_stem("Boston seaport: rain") == "Boston_seaport__rain"
    assert safe_stem("...dots") == "dots"
    for bad in ("../x", "x/y", "/abs", "..", ".", "", "   ", "C:evil", "nul\x00byte", "back\\slash"):
        with pytest.raises(DataError):
            safe_stem(bad)
    assert output_file(Path("recordings"), "a b").as_posix() == "recordings/a_b.rrd"


# --- threads -------------------------------------------------------------------------------------------------
def test_explicit_threads_survive_the_viewers_default(tiny):
    from occmodel.runtime import threads
    from occviz.pipeline.sources import load_predictor

    before = torch.get_num_threads()
    try:
        threads._explicit = None
        load_predictor(tiny, "cpu")
        assert torch.get_num_threads() == 1  # the viewer's default on the CPU
        threads.set_threads(3)
        load_predictor(tiny, "cpu")
        assert torch.get_num_threads() == 3
    finally:
        threads._explicit = None
        torch.set_num_threads(before)


def test_bench_scene_reports_the_threads_asked_for(tiny, small_dataset):
    r = run_cli("occviz", "bench", "scene", "--dataroot", small_dataset, "--checkpoint", tiny, "--frames", 1,
            "--viser-frames", 0, "--threads", 2)
    assert r.returncode == 0, r.stderr
    assert "2 torch threads" in r.stdout, r.stdout

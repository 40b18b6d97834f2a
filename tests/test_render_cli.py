"""`occviz render` end to end: the keyframes it draws, the sidecar, the errors panel against the error voxels
computed here from the files, the LiDAR overlay against the devkit's counts, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import DEVKIT_COUNTS
from occmodel.classes import FREE
from occviz.cli import app
from picture_util import panel_and_expected

PREDS = Path(__file__).parent / "data" / "small-preds"
CAMS = {"cam_front_left", "cam_front", "cam_front_right", "cam_back_left", "cam_back", "cam_back_right"}


def render(*args):
    return CliRunner().invoke(app, ["render", *map(str, args)])


@pytest.fixture(scope="module")
def mp4(small_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "scene.mp4"
    r = render("scene-0001", "--dataroot", small_dataset, "--pred", PREDS, "--out", out, "--size", "1280x720",
               "--view", "top", "--overlay", "errors")
    assert r.exit_code == 0, r.output
    return out


def test_video_has_one_picture_per_keyframe_and_a_sidecar(mp4, small_dataset):
    from occmodel.data.nuscenes import NuScenes

    cap = cv2.VideoCapture(str(mp4))
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    n = 0
    while cap.read()[0]:
        n += 1
    assert fourcc in ("avc1", "h264") and n == 3
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (1280, 720)
    side = json.loads(mp4.with_suffix(".json").read_text())
    ds = NuScenes(small_dataset)
    assert side["size"] == [1280, 720]
    assert [f["sample_token"] for f in side["frames"]] == ds.sample_tokens("scene-0001")
    names = {p["name"] for p in side["frames"][0]["panels"]}
    assert names == {"3d/gt", "3d/pred", "3d/errors", "bev/gt", "bev/pred"} | {f"cam/{c}" for c in CAMS}


def test_errors_panel_shows_exactly_the_error_voxels(mp4, small_dataset, tmp_path):
    """The errors panel of keyframe 0 equals the rasterizer's drawing of the error voxels computed here from
    the files (mask_camera, occupancy and labels), with the viewer's error colours."""
    from occmodel.data.nuscenes import NuScenes
    from occviz.layers.frame import ERROR_COLORS

    ds = NuScenes(small_dataset)
    token = ds.sample_tokens("scene-0001")[0]
    png = tmp_path / "f.png"
    r = render(token, "--dataroot", small_dataset, "--pred", PREDS, "--out", png, "--size", "1280x720", "--view", "top")
    assert r.exit_code == 0, r.output
    with np.load(small_dataset / "gts" / "scene-0001" / token / "labels.npz") as z:
        gt, mask = z["semantics"], z["mask_camera"].astype(bool)
    with np.load(PREDS / f"{token}.npz") as z:
        pred = z["semantics"]
    occ_p, occ_g = pred != FREE, gt != FREE
    sets = {"tp": occ_p & occ_g & (pred == gt) & mask, "fp": occ_p & ~occ_g & mask, "fn": ~occ_p & occ_g & mask,
            "wrong_class": occ_p & occ_g & (pred != gt) & mask}
    ijk = np.concatenate([np.argwhere(v) for v in sets.values()])
    colors = np.concatenate([np.repeat(ERROR_COLORS[k][None], v.sum(), 0) for k, v in sets.items()])
    drawn, expected = panel_and_expected(png, "3d/errors", ijk, colors)
    h, w = drawn.shape[:2]
    painted = expected.any(axis=2)
    assert painted.sum() > 1000
    # the caption covers a corner of the panel; everywhere else the panel is the drawing
    caption = np.zeros_like(painted)
    caption[: h // 8, : w // 3] = True
    caption[[0, -1], :] = caption[:, [0, -1]] = True  # the thin frame between views
    same = (np.abs(drawn.astype(int) - expected.astype(int)).max(axis=2) <= 1) | caption | ~painted
    bad = np.argwhere(~same)
    assert same.all(), (len(bad), bad[:10], drawn[tuple(bad[0])], expected[tuple(bad[0])])


def test_lidar_overlay_is_the_devkit_projection(real_frame):
    """On the real keyframe each camera panel's LiDAR dots sit at the viewer's projection, whose counts are the
    nuScenes devkit's (SOURCE.md)."""
    from occviz.layers.frame import sensor_layers
    from occviz.sinks.render.sink import draw_lidar

    layers = sensor_layers(real_frame)
    for channel, cam in layers.cameras.items():
        pts = cam.lidar_2d
        assert len(pts.positions) == DEVKIT_COUNTS[channel], channel
        blank = np.zeros((*cam.image_hw, 3), np.uint8)
        dots = draw_lidar(blank, pts.positions, np.full_like(pts.colors, 255), radius=1).any(axis=2)
        u, v = np.rint(pts.positions[:, 0]).astype(int), np.rint(pts.positions[:, 1]).astype(int)
        inside = (u >= 0) & (u < cam.image_hw[1]) & (v >= 0) & (v < cam.image_hw[0])
        assert dots[v[inside], u[inside]].all()
        near = np.zeros_like(dots)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                uu, vv = np.clip(u + du, 0, cam.image_hw[1] - 1), np.clip(v + dv, 0, cam.image_hw[0] - 1)
                near[vv, uu] = True
        assert not (dots & ~near).any()  # nothing drawn away from a projected point


@pytest.mark.parametrize("args, needle", [
    (["--view", "spin"], "--view spin"),
    (["--eye", "1,2"], "--eye"),
    (["--out", "{tmp}/x.gif"], "unknown extension"),
    (["--out", "{tmp}/no/such/dir/x.mp4"], "no/such/dir"),
    (["--size", "640x480"], "--size"),
    (["--overlay", "depth"], "--overlay depth"),
])
def test_bad_input_is_one_line_and_writes_nothing(small_dataset, tmp_path, args, needle):
    args = [a.format(tmp=tmp_path) for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "x.mp4")]
    r = render("scene-0001", "--dataroot", small_dataset, "--no-model", *args)
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output
    assert not any(tmp_path.rglob("*.*"))


def test_a_session_with_render_draws_its_keyframes(small_dataset, tmp_path):
    from rich.console import Console

    from occviz.sessions import parse_session, run_session

    toml = f'''
[data]
source = "folder"
dataroot = "{small_dataset}"
[select]
samples = ["{{a}}", "{{b}}"]
[model]
pred = "{PREDS}"
[render]
out = "{tmp_path / 'review'}"
view = "top"
size = "1280x720"
'''
    from occmodel.data.nuscenes import NuScenes

    tokens = NuScenes(small_dataset).sample_tokens("scene-0002")
    s = parse_session(toml.replace("{a}", tokens[2]).replace("{b}", tokens[0]), "review.toml")
    run_session(s, out=Console(file=open("/dev/null", "w")))
    side = json.loads((tmp_path / "review" / "frames.json").read_text())
    assert [f["sample_token"] for f in side["frames"]] == [tokens[2], tokens[0]]  # the session's order
    assert sorted(p.name for p in (tmp_path / "review").glob("*.png")) == ["000000.png", "000001.png"]


@pytest.mark.parametrize("line, needle", [('view = "spin"', "--view spin"), ('eye = [1, 2]', "render.eye"),
                                          ('overlay = "x"', "render.overlay"), ('size = "10x10"', "--size")])
def test_a_bad_render_section_names_the_key(line, needle):
    from occviz.sessions import SessionError, parse_session

    with pytest.raises(SessionError, match=needle.replace("[", r"\[")) as e:
        parse_session(f'[select]\nscenes = "first"\n[render]\nout = "x.mp4"\n{line}\n', "s.toml")
    assert "s.toml" in str(e.value)

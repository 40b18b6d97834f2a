"""The render writers: an MP4 that decodes back as H.264, atomic outputs, PNG and folder round trips."""

import json
import os

import cv2
import numpy as np
import pytest

from occmodel.runtime.errors import DataError
from occviz.system import children
from occviz.sinks.render.video import FOLDER_SIDECAR, Mp4Writer, open_output, sidecar_path, write_png

SIZE = (320, 240)


def pictures(n):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        img = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
        img[:, : 20 * (i + 1)] = (200, 60, 30)  # a growing red band: frames differ
        img[100:140, 100:140] = rng.integers(0, 255, 3)
        out.append(img)
    return out


def entry(i):
    return {"sample_token": f"t{i}", "timestamp": 1000 * i, "panels": []}


def leftovers(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


def test_mp4_decodes_as_h264_with_every_frame(tmp_path):
    path = tmp_path / "scene.mp4"
    with open_output(path, SIZE, fps=2) as out:
        for i, img in enumerate(pictures(5)):
            out.add(img, entry(i))
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode(errors="replace").lower()
    assert fourcc in ("avc1", "h264"), fourcc
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == SIZE
    assert round(cap.get(cv2.CAP_PROP_FPS)) == 2
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr[..., ::-1])
    assert len(frames) == 5 == int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    for got, want in zip(frames, pictures(5)):  # lossy, but the same pictures
        assert np.abs(got.astype(int) - want).mean() < 6
    side = json.loads(sidecar_path(path).read_text())
    assert side["size"] == list(SIZE) and [f["sample_token"] for f in side["frames"]] == [f"t{i}" for i in range(5)]
    assert leftovers(tmp_path) == []


def test_interrupted_mp4_leaves_nothing_and_keeps_the_old_file(tmp_path):
    path = tmp_path / "scene.mp4"
    path.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        with open_output(path, SIZE) as out:
            for i, img in enumerate(pictures(3)):
                out.add(img, entry(i))
                if i == 1:
                    raise KeyboardInterrupt
    assert path.read_bytes() == b"old" and not sidecar_path(path).exists()
    assert leftovers(tmp_path) == []
    assert children.live() == []  # the encoder did not outlive the write


def test_error_in_mp4_writer_kills_encoder(tmp_path):
    with pytest.raises(RuntimeError):
        with Mp4Writer(tmp_path / "a.mp4", SIZE) as w:
            w.write(pictures(1)[0])
            proc = w._proc
            raise RuntimeError("boom")
    assert proc.poll() is not None and os.listdir(tmp_path) == []


def test_odd_size_is_refused(tmp_path):
    with pytest.raises(DataError, match="even"):
        Mp4Writer(tmp_path / "a.mp4", (321, 240))


def test_png_round_trip_and_sidecar(tmp_path):
    img = pictures(1)[0]
    path = tmp_path / "pic.png"
    with open_output(path, SIZE) as out:
        out.add(img, entry(0))
    assert np.array_equal(cv2.imread(str(path))[..., ::-1], img)
    assert json.loads((tmp_path / "pic.json").read_text())["frames"][0]["sample_token"] == "t0"
    write_png(tmp_path / "b.png", img)
    assert np.array_equal(cv2.imread(str(tmp_path / "b.png"))[..., ::-1], img)
    with pytest.raises(DataError, match="one picture"):
        with open_output(tmp_path / "c.png", SIZE) as out:
            out.add(img, entry(0))
            out.add(img, entry(1))
    assert not (tmp_path / "c.png").exists() and leftovers(tmp_path) == []


def test_png_folder_round_trip_atomic(tmp_path):
    folder = tmp_path / "frames"
    with open_output(folder, SIZE) as out:
        for i, img in enumerate(pictures(3)):
            out.add(img, entry(i))
    side = json.loads((folder / FOLDER_SIDECAR).read_text())
    assert [f["file"] for f in side["frames"]] == ["000000.png", "000001.png", "000002.png"]
    for f, img in zip(side["frames"], pictures(3)):
        assert np.array_equal(cv2.imread(str(folder / f["file"]))[..., ::-1], img)
    with pytest.raises(DataError, match="not empty"):
        open_output(folder, SIZE)
    with pytest.raises(KeyboardInterrupt):  # an interrupted overwrite leaves the old folder as it was
        with open_output(folder, SIZE, overwrite=True) as out:
            out.add(pictures(1)[0], entry(9))
            raise KeyboardInterrupt
    assert sorted(os.listdir(folder)) == ["000000.png", "000001.png", "000002.png", FOLDER_SIDECAR]
    assert leftovers(tmp_path) == []

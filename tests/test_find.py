"""`occviz find`: every query option on the small dataset, the expected matches worked out in this file from the
label files (np.load), the tables' JSON and a projection written in tests/content_util.py; bad queries; the JSON,
recording, session and picture outputs; sessions holding a query; the Viser page's find box."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from content_util import Tables, Truth
from occviz.cli import app
from test_content_index import PLACED, write_boxes


@pytest.fixture(autouse=True)
def own_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.getbasetemp() / "find-cache"))


@pytest.fixture(scope="module")
def truth(small_dataset):
    t = Tables(small_dataset)
    return t, Truth(t)


def find(root, *args, expect: int = 0) -> dict:
    r = CliRunner().invoke(app, ["find", "--dataroot", str(root), *map(str, args), "--json", "-"])
    assert r.exit_code == expect, r.output
    return json.loads(r.stdout) if expect == 0 else r.output


def tokens(doc: dict) -> list[str]:
    return [m["sample_token"] for m in doc["matches"]]


def expected(t: Tables, keep) -> list[str]:
    return [tok for scene, i, tok in t.keyframes if keep(scene, i, tok)]


def test_has_counts_the_class_inside_the_mask_with_at_least_min_voxels(small_dataset, truth):
    t, tr = truth
    cars = {tok: tr.count(sc, tok, "car") for sc, _, tok in t.keyframes}
    n = sorted(cars.values())[len(cars) // 2]  # about half the keyframes have this many cars or more
    doc = find(small_dataset, "--has", "car", "--min-voxels", n)
    want = expected(t, lambda sc, i, tok: cars[tok] >= n)
    assert tokens(doc) == want and 0 < len(want) < len(t.keyframes)
    assert [m["figures"]["voxels.car"] for m in doc["matches"]] == [cars[tok] for tok in want]
    assert doc["keyframes_searched"] == len(t.keyframes) and doc["matched"] == len(want)


@pytest.mark.parametrize("args, kw", [
    (["--has", "pedestrian", "--within", 20], {"cls": "pedestrian", "within": 20}),
    (["--has", "car", "--within", 40, "--camera", "CAM_BACK"], {"cls": "car", "within": 40, "camera": "CAM_BACK"}),
    (["--has", "bus", "--in-view", "--min-voxels", 40], {"cls": "bus", "any_camera": True, "n": 40}),
    (["--has", "manmade", "--outside-mask", "--min-voxels", 3000], {"cls": "manmade", "outside": True, "n": 3000}),
])
def test_distance_camera_view_and_mask_narrow_the_region_counted(small_dataset, truth, args, kw):
    t, tr = truth
    n = kw.pop("n", 1)
    cls = kw.pop("cls")
    counts = {tok: tr.count(sc, tok, cls, **kw) for sc, _, tok in t.keyframes}
    doc = find(small_dataset, *args)
    assert tokens(doc) == expected(t, lambda sc, i, tok: counts[tok] >= n)
    assert [m["figures"][f"voxels.{cls}"] for m in doc["matches"]] == [counts[x] for x in tokens(doc)]


def test_several_classes_all_hold_and_limit_keeps_the_first(small_dataset, truth):
    t, tr = truth
    both = expected(t, lambda sc, i, tok: tr.count(sc, tok, "car", within=20) > 0 and tr.count(sc, tok, "vegetation", within=20) > 0)
    assert tokens(find(small_dataset, "--has", "car", "--has", "vegetation", "--within", 20)) == both
    assert tokens(find(small_dataset, "--has", "car", "--has", "vegetation", "--within", 20, "--limit", 2)) == both[:2]


def test_scene_description_name_and_split(small_dataset, truth):
    t, _ = truth
    night = expected(t, lambda sc, i, tok: "night" in t.description[sc].lower())
    assert tokens(find(small_dataset, "--scene-desc", "NIGHT")) == night and 0 < len(night) < len(t.keyframes)
    first = t.keyframes[0][0]
    assert tokens(find(small_dataset, "--scene", first)) == expected(t, lambda sc, i, tok: sc == first)
    splits = json.loads((small_dataset / "annotations.json").read_text())
    assert tokens(find(small_dataset, "--split", "val")) == expected(t, lambda sc, i, tok: sc in splits["val_split"])


def test_where_on_the_index_s_counts(small_dataset, truth):
    t, tr = truth
    cars = {tok: tr.count(sc, tok, "car") for sc, _, tok in t.keyframes}
    n = sorted(cars.values())[len(cars) // 2]
    doc = find(small_dataset, "--where", f"voxels.car < {n} and voxels.vegetation >= 1")
    assert tokens(doc) == expected(t, lambda sc, i, tok: cars[tok] < n and tr.count(sc, tok, "vegetation") >= 1)


@pytest.fixture
def boxed(small_dataset, tmp_path) -> Path:
    out = tmp_path / "boxed"
    shutil.copytree(small_dataset / "v1.0-mini", out / "v1.0-mini")
    for name in ("gts", "samples", "sweeps", "annotations.json"):
        (out / name).symlink_to(small_dataset / name)
    t = Tables(out)
    write_boxes(out, t, {t.keyframes[0][2]: PLACED, t.keyframes[2][2]: PLACED[2:]})
    return out


def test_box_queries_by_category_prefix_or_class_in_distance_and_view(boxed):
    t = Tables(boxed)
    k0, k2 = t.keyframes[0][2], t.keyframes[2][2]
    # keyframe 0: cars 10 m ahead and 25 m behind, a pedestrian 12 m to the right, a truck 49 m away; keyframe 2 the last two
    doc = find(boxed, "--box", "car")
    assert tokens(doc) == [k0] and doc["matches"][0]["figures"] == {"boxes.car": 2}
    assert tokens(find(boxed, "--box", "vehicle")) == [k0, k2]  # a prefix: cars and trucks
    assert tokens(find(boxed, "--box", "vehicle.car", "--within", 20, "--camera", "CAM_FRONT")) == [k0]
    assert tokens(find(boxed, "--box", "car", "--camera", "CAM_BACK")) == [k0]
    assert tokens(find(boxed, "--box", "car", "--within", 20, "--camera", "CAM_BACK")) == []
    assert tokens(find(boxed, "--box", "truck", "--within", 40)) == []  # 49 m: beyond the bands
    assert tokens(find(boxed, "--box", "pedestrian", "--within", 20)) == [k0, k2]
    assert tokens(find(boxed, "--box", "bus")) == []  # a class no box of this dataset has
    assert tokens(find(boxed, "--where", "boxes.human.pedestrian >= 1 and boxes.car == 0")) == [k2]


def test_where_on_scores_of_a_prediction_folder(small_dataset, truth, tmp_path):
    """Frames whose prediction is the ground truth score mIoU 1, those predicted all free 0."""
    t, tr = truth
    preds = tmp_path / "preds"
    preds.mkdir()
    for n, (sc, _, tok) in enumerate(t.keyframes):
        sem = t.labels(sc, tok)["semantics"] if n % 2 == 0 else np.full((200, 200, 16), 17, np.uint8)
        np.savez_compressed(preds / f"{tok}.npz", semantics=sem)
    doc = find(small_dataset, "--pred", preds, "--where", "miou < 0.5")
    assert tokens(doc) == [tok for n, (_, _, tok) in enumerate(t.keyframes) if n % 2]
    assert all(m["figures"]["miou"] == 0.0 for m in doc["matches"])
    good = find(small_dataset, "--pred", preds, "--has", "car", "--where", "car_iou >= 0.99 and iou > 0.99")
    assert tokens(good) == [tok for n, (sc, _, tok) in enumerate(t.keyframes) if n % 2 == 0 and tr.count(sc, tok, "car")]


@pytest.mark.parametrize("args, says", [
    (["--has", "buss"], "unknown class; did you mean bus?"),
    (["--where", "mIoU < 0.3"], "unknown field; did you mean miou?"),
    (["--where", "voxels.carr > 3"], "unknown class; did you mean car?"),
    (["--where", "miou << 0.3"], "unknown operator '<<'"),
    (["--where", "miou = 0.3"], "did you mean ==?"),
    (["--camera", "CAM_FRNT"], "did you mean CAM_FRONT?"),
    (["--within", 25], "use --within 20 or --within 40"),
    (["--scene", "scene-00001"], "unknown scene"),
])
def test_a_bad_query_is_one_line_naming_it_and_exit_2(small_dataset, args, says):
    text = find(small_dataset, *args, expect=2)
    assert says in text and "Traceback" not in text and len(text.strip().splitlines()) == 1, text


def test_a_split_outside_the_choices_is_refused_by_the_parser(small_dataset):
    from conftest import refused_choice

    r = CliRunner().invoke(app, ["find", "--dataroot", str(small_dataset), "--split", "test"])
    refused_choice(r, "--split", "test", "train", "val")


def test_a_box_query_on_a_dataset_without_boxes_is_one_line(small_dataset, tmp_path):
    out = tmp_path / "boxless"
    shutil.copytree(small_dataset / "v1.0-mini", out / "v1.0-mini")
    for name in ("gts", "samples", "sweeps", "annotations.json"):
        (out / name).symlink_to(small_dataset / name)
    for table in ("sample_annotation", "instance"):  # the tables as a dataset without annotations ships them
        (out / "v1.0-mini" / f"{table}.json").write_text("[]")
    text = find(out, "--box", "car", expect=2)  # what boxes a dataset has is known once it is indexed (said first)
    lines = text.strip().splitlines()
    assert "no 3D boxes" in lines[-1] and "Traceback" not in text and len(lines) <= 2, text


def test_an_unknown_box_name_gets_the_nearest(boxed):
    assert "did you mean car?" in find(boxed, "--box", "carr", expect=2)


def test_outputs_json_recording_session_and_pictures(small_dataset, truth, tmp_path):
    from occviz.sessions import parse_session
    from viewer_support import rank_rows

    t, tr = truth
    want = expected(t, lambda sc, i, tok: tr.count(sc, tok, "car", within=20) > 0)[:2]
    out = tmp_path / "out"
    out.mkdir()
    r = CliRunner().invoke(app, ["find", "--dataroot", str(small_dataset), "--has", "car", "--within", "20", "--limit", "2",
                                 "--json", str(out / "found.json"), "--out", str(out / "found.rrd"),
                                 "--session", str(out / "found.toml"), "--render", str(out / "pictures")])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "found.json").read_text())
    assert tokens(doc) == want and doc["query"] == "--has car --within 20 --limit 2"
    assert [(m["scene"], m["frame"]) for m in doc["matches"]] == [(sc, i) for sc, i, tok in t.keyframes if tok in want]
    # the recording: the matches on the rank timeline, the summary listing them in order
    assert sorted({rk for rk, _ in rank_rows(out / "found.rrd", "world/ego/lidar", "Points3D:positions")}) == [1, 2]
    from rrdutil import Recording

    summary = "".join(Recording(out / "found.rrd").rows("summary", "TextDocument:text")[0][1])
    assert summary.index(want[0]) < summary.index(want[1])
    s = parse_session((out / "found.toml").read_text(), "found.toml")
    assert list(s.samples) == want and s.backend == "rerun" and s.dataroot == small_dataset and not s.model
    side = json.loads((out / "pictures" / "frames.json").read_text())
    assert [f["sample_token"] for f in side["frames"]] == want and len(list((out / "pictures").glob("*.png"))) == 2


def test_no_match_writes_nothing_and_says_so(small_dataset, tmp_path):
    r = CliRunner().invoke(app, ["find", "--dataroot", str(small_dataset), "--has", "car", "--min-voxels", "100000000",
                                 "--out", str(tmp_path / "x.rrd")])
    assert r.exit_code == 0 and "no keyframe matches" in r.output and not (tmp_path / "x.rrd").exists()


def test_a_session_may_select_by_a_find_query(small_dataset, truth, tmp_path):
    from occviz.sessions import SessionError, parse_session, run_session

    t, tr = truth
    want = expected(t, lambda sc, i, tok: tr.count(sc, tok, "pedestrian", within=20) > 0 and "night" in t.description[sc].lower())
    text = (f'name = "peds"\n[data]\nsource = "folder"\ndataroot = "{small_dataset}"\n[select]\n'
            'find = "--has pedestrian --within 20 --scene-desc night"\n[model]\nenabled = false\n[view]\nbackend = "rerun"\n'
            f'[output]\ndir = "{tmp_path}"\n')
    paths = run_session(parse_session(text, "peds.toml"))
    from rrdutil import Recording

    summary = "".join(Recording(paths[0]).rows("summary", "TextDocument:text")[0][1])
    assert want and all(tok in summary for tok in want)
    with pytest.raises(SessionError, match="did you mean --has"):
        parse_session('[select]\nfind = "--hass bus"\n', "bad.toml")


def test_the_viser_find_box_lists_this_scene_s_matches_and_jumps_to_them(small_dataset, truth):
    from occmodel.data.nuscenes import NuScenes
    from occviz.pipeline.show import viser_app

    t, tr = truth
    ds = NuScenes(small_dataset)
    scene = t.keyframes[0][0]
    application = viser_app(ds, scene, None, port=0)
    application.serve()
    try:
        cls = next(c for c in ("car", "pedestrian", "vegetation", "manmade")
                   if any(tr.count(sc, tok, c, within=20, camera="CAM_FRONT") for sc, _, tok in t.keyframes if sc == scene))
        got = application.find.run(f"--has {cls} --within 20 --camera CAM_FRONT")
        want = [i for sc, i, tok in t.keyframes if sc == scene and tr.count(sc, tok, cls, within=20, camera="CAM_FRONT")]
        assert [i for _, i in got] == want
        assert application.frame_slider.value == want[0]
        application.find.run("--has buss")
        assert "did you mean bus?" in application.find.status.content and application.find.matches == []
    finally:
        application.stop()



def test_a_viser_session_with_a_find_query_opens_the_first_match_with_the_query_in_the_box(small_dataset, truth):
    from occviz.sessions import parse_session, run_session

    t, tr = truth
    text = (f'[data]\nsource = "folder"\ndataroot = "{small_dataset}"\n[select]\nfind = "--has car --within 20 --limit 1"\n'
            '[model]\nenabled = false\n[view]\nbackend = "viser"\nport = 0\n')
    first = next((sc, i) for sc, i, tok in t.keyframes if tr.count(sc, tok, "car", within=20))
    application = run_session(parse_session(text, "viser.toml"), block=False)
    try:
        assert application.scene.name == first[0] and application.frame_slider.value == first[1]
        assert application.find.query.value == "--has car --within 20 --limit 1"
    finally:
        application.stop()

"""What the product writes is what it wrote before: a comparison recording and the eval figures of
prediction folders on the small fixture dataset, against tests/data (made with an earlier build; its
README says how). Folders, not the model: their numbers do not depend on the CPU's float arithmetic."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from rrdutil import digest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
PREDS = "tests/data/small-preds"  # as the figures were made: relative to the repository (summaries name the folder)
TIMING = {"seconds", "median_latency_s"}  # wall-clock figures differ run to run
# The summary document names the prediction folders as the command line spelled them, and the stored
# digest was made with a spelling this test cannot reproduce (the same command on the code that made
# it gives this test's text, not the stored hash): its text is compared by content below instead.
SPELLED = {("summary", "TextDocument:text")}
# What the recording gained since the figures were made: RayIoU's per-frame scalars (both models) and the
# first model's rays layer. Everything the recording held before is still there with the same data.
ADDED = {"metrics/rayiou", "metrics/rayiou/1", "metrics/rayiou/2", "metrics/rayiou/4",
         "metrics/models/b/rayiou", "metrics/models/b/rayiou/1", "metrics/models/b/rayiou/2", "metrics/models/b/rayiou/4",
         *(f"world/ego/rays/{o}" for o in ("tp", "early", "late", "wrong_class", "missed")),
         # and the 3D boxes the dataset's annotation tables now hold, with their wireframes on every camera
         "world/ego/boxes", "world/ego/boxes/velocity",
         *(f"world/ego/{cam}/boxes" for cam in ("cam_front", "cam_front_left", "cam_front_right", "cam_back",
                                                "cam_back_left", "cam_back_right"))}
# What was recoloured since: the error colours (occviz.layers.frame.ERROR_COLORS, chosen apart from every class
# colour and for colour-blind readers), so the error voxels' colours and the error overlays' pixels differ; the
# voxels themselves are compared as before, and each error layer's colour is checked against the palette below.
ERROR_LAYERS = [f"world/ego/occ/{m}errors/{e}" for m in ("", "models/b/") for e in ("tp", "fp", "fn", "wrong_class")]
RECOLOURED = {(p, "VoxelGridMap:colors") for p in ERROR_LAYERS} | {
    (f"world/ego/{cam}/overlay/{m}errors", "EncodedImage:blob") for m in ("", "models/b/")
    for cam in ("cam_front", "cam_front_left", "cam_front_right", "cam_back", "cam_back_left", "cam_back_right")}


def test_comparison_recording_is_unchanged(small_dataset, tmp_path, monkeypatch):
    from occviz.cli import app

    monkeypatch.chdir(REPO)
    r = CliRunner().invoke(app, ["export", "scene-0001", "--dataroot", str(small_dataset), "--out", str(tmp_path),
                                 "--pred", str(PREDS), "--pred", str(PREDS), "--pred-name", "a", "--pred-name", "b"])
    assert r.exit_code == 0, r.output
    got = digest(tmp_path / "scene-0001.rrd")
    want = json.loads((DATA / "small-compare-digest.json").read_text())
    assert set(got) - set(want) == ADDED and set(want) <= set(got), "entities differ"
    for entity, components in want.items():
        assert sorted(got[entity]) == sorted(components), entity
        for comp, frames in components.items():
            if (entity, comp) not in SPELLED | RECOLOURED:
                assert got[entity][comp] == frames, f"{entity} {comp}"
    import numpy as np

    from occviz.layers.frame import ERROR_COLORS
    from occviz.layers.names import entity_template
    from rrdutil import Recording

    rec = Recording(tmp_path / "scene-0001.rrd")
    coloured = 0
    for path in ERROR_LAYERS:  # rerun packs colours as 0xRRGGBBAA
        want_colour = int.from_bytes(bytes([*map(int, ERROR_COLORS[path.rsplit("/", 1)[1]]), 255]), "big")
        cols = {c for _, v in rec.rows(path, "VoxelGridMap:colors") for c in np.asarray(v).reshape(-1).tolist()}
        assert cols <= {want_colour}, path
        coloured += bool(cols)
    assert coloured >= 4  # tp at least, for both models, and some error of each

    assert [e for e in got if entity_template(e) is None] == []  # every path is one occviz.layers.names defines
    (_, text), = rec.rows("summary", "TextDocument:text")
    text = text[0]
    assert f"A = a: predictions from {PREDS}" in text and f"B = b: predictions from {PREDS}" in text
    assert "| miou | 57.2 | 57.2 | +0.0 |" in text and "3 frames scored" in text


def test_folder_eval_figures_are_unchanged(small_dataset, tmp_path, monkeypatch):
    from occmodel.cli import app

    monkeypatch.chdir(REPO)
    js = tmp_path / "eval.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(small_dataset), "--split", "train", "--pred", str(PREDS), "--json", str(js)])
    assert r.exit_code == 0, r.output
    got = json.loads(js.read_text())
    want = json.loads((DATA / "small-preds-eval.json").read_text())
    for key, value in want.items():
        if key not in TIMING:
            assert got[key] == value, key  # floats exactly: the integer confusion sums the same in any order

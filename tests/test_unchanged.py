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
         *(f"world/ego/rays/{o}" for o in ("tp", "early", "late", "wrong_class", "missed"))}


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
            if (entity, comp) not in SPELLED:
                assert got[entity][comp] == frames, f"{entity} {comp}"
    from occviz.layers.names import entity_template
    from rrdutil import Recording

    assert [e for e in got if entity_template(e) is None] == []  # every path is one occviz.layers.names defines
    (_, text), = Recording(tmp_path / "scene-0001.rrd").rows("summary", "TextDocument:text")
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

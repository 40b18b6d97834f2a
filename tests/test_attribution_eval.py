"""`occmodel eval --json` carries the attribution of the split, and it adds up to the confusion matrix."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from occmodel.classes import FREE
from occmodel.cli import app


def test_eval_json_attribution_matches_the_confusion(small_dataset, tmp_path):
    js = tmp_path / "eval.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(small_dataset), "--split", "train", "--limit", "2", "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "Where the missed voxels were lost" in r.output
    res = json.loads(js.read_text())
    conf = np.array(res["confusion"])
    occ = np.arange(18) != FREE
    fn = int(conf[occ, FREE].sum())  # occupied in GT, predicted free
    both = conf[np.ix_(occ, occ)]
    wrong = int(both.sum() - np.trace(both))  # occupied in both, labels differ
    a = res["attribution"]
    assert a["frames"] == res["frames"] == 2 and a["frames_without_levels"] == 0
    assert (a["false_negatives"], a["counts"]["wrong_class"]) == (fn, wrong)
    assert sum(a["counts"].values()) == a["missed"] == fn + wrong
    assert sum(sum(row.values()) for row in a["by_band"].values()) == fn + wrong
    assert sum(sum(row.values()) for row in a["by_class"].values()) == fn + wrong
    # per-class rows are the confusion's rows: each GT class's misses = its row minus the diagonal
    for name, row in a["by_class"].items():
        c = res["class_names"].index(name)
        assert sum(row.values()) == int(conf[c].sum() - conf[c, c])
    assert [lv["stride"] for lv in a["levels"]][-1] == [1, 1, 1]

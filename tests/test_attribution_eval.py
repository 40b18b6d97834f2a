"""`occmodel eval --json` carries the attribution of the split, and it adds up to the confusion matrix."""

from __future__ import annotations

import numpy as np

from occmodel.classes import FREE


def test_eval_json_attribution_matches_the_confusion(small_eval):
    output, res = small_eval
    assert "Where the missed voxels were lost" in output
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


def test_eval_of_a_prediction_folder_says_it_cannot_be_traced(small_dataset, tmp_path):
    from occmodel.data.nuscenes import NuScenes
    from occmodel.data.keyframes import split_tokens
    from occmodel.pipeline.evaluate import evaluate, to_json

    ds = NuScenes(small_dataset)
    tokens = split_tokens(ds, "val")
    folder = tmp_path / "pred"
    folder.mkdir()
    for tok in tokens:  # the labels of a folder: all free, so everything is missed, and none of it traceable
        np.savez_compressed(folder / f"{tok}.npz", semantics=np.full((200, 200, 16), FREE, np.uint8))
    res = evaluate(ds, pred=folder, progress=False)
    a = to_json(res)["attribution"]
    assert res["frames"] == len(tokens) > 0
    assert (a["frames"], a["frames_without_levels"], a["missed"]) == (0, len(tokens), 0)
    assert "loaded from a directory have no levels" in a["note"]
    assert f"Not traced in {len(tokens)} frame" in res["attribution"].markdown()

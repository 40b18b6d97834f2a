"""The label audit where it shows: `occviz scene --audit` records each check's flagged voxels at
world/ego/audit/<check> (checked against labels outside both masks counted here from the files), pictures draw
them over the 3D ground truth, and sessions take an audit list (an unknown check named in one line)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from occmodel.classes import FREE, PALETTE
from occmodel.data.nuscenes import NuScenes
from occmodel.eval.audit import CHECKS
from occviz.cli import app
from picture_util import panel_and_expected
from occviz.layers.audit import AUDIT_COLORS
from occviz.layers.names import entity_template
from test_audit import copy_of, no_annotations, read, write


@pytest.fixture
def planted(small_dataset, tmp_path):
    """A copy whose keyframe 1 of scene-0001 has 300 extra labels outside both masks: (root, tokens)."""
    root = copy_of(small_dataset, tmp_path / "data")
    tokens = NuScenes(root).sample_tokens("scene-0001")
    arr = read(root, "scene-0001", tokens[1])
    free_unseen = np.argwhere((arr["semantics"] == FREE) & (arr["mask_lidar"] == 0) & (arr["mask_camera"] == 0))
    pick = free_unseen[np.random.default_rng(3).choice(len(free_unseen), 300, replace=False)]
    arr["semantics"][tuple(pick.T)] = 15
    write(root, "scene-0001", tokens[1], arr)
    return root, tokens


def test_scene_records_each_checks_voxels_under_world_ego_audit(planted, tmp_path):
    from rrdutil import Recording

    root, tokens = planted
    rrd = tmp_path / "audited.rrd"
    r = CliRunner().invoke(app, ["scene", "scene-0001", "--dataroot", str(root), "--no-model", "--audit", "--save", str(rrd)])
    assert r.exit_code == 0, r.output
    rec = Recording(rrd)
    audit_paths = {p for p in rec.paths if p.startswith("world/ego/audit/")}
    assert audit_paths == {f"world/ego/audit/{c}" for c in CHECKS}  # the synthetic tables have boxes: every check runs
    assert all(entity_template(p) is not None for p in rec.paths if not p.startswith("__"))  # __properties: rerun's own
    rows = dict(rec.rows("world/ego/audit/unobserved", "VoxelGridMap:voxel_indices"))
    colours = dict(rec.rows("world/ego/audit/unobserved", "VoxelGridMap:colors"))
    for t, token in enumerate(tokens):
        arr = read(root, "scene-0001", token)
        want = np.argwhere((arr["semantics"] != FREE) & (arr["mask_lidar"] == 0) & (arr["mask_camera"] == 0))
        got = np.asarray(rows[t]).reshape(-1, 3)
        assert set(map(tuple, got.tolist())) == set(map(tuple, want.tolist()))
        rgb = np.asarray(colours[t], np.uint32)  # rerun packs colours as 0xRRGGBBAA
        assert np.all(rgb >> 8 == int.from_bytes(bytes(AUDIT_COLORS["unobserved"]), "big"))


@pytest.mark.slow  # audits a scene and draws or records it
def test_render_draws_the_flagged_voxels_over_the_ground_truth(planted, tmp_path):
    """The 3D ground-truth panel of an --audit picture equals the rasterizer's drawing of the ground truth with
    the voxels `occviz audit --json` lists drawn on top in their check's colour."""

    root, tokens = planted
    no_annotations(root)  # the boxes' wireframes would be drawn over the panel too
    token = tokens[1]
    js = tmp_path / "audit.json"
    r = CliRunner().invoke(app, ["audit", "--dataroot", str(root), "--scene", "scene-0001", "--json", str(js)])
    assert r.exit_code == 0, r.output
    entry = next(k for k in json.loads(js.read_text())["keyframes"] if k["sample_token"] == token)
    png = tmp_path / "f.png"
    r = CliRunner().invoke(app, ["render", token, "--dataroot", str(root), "--no-model", "--audit", "--out", str(png),
                                 "--size", "1280x720", "--view", "top"])
    assert r.exit_code == 0, r.output
    gt = read(root, "scene-0001", token)["semantics"]
    flagged = [(tuple(v), AUDIT_COLORS[c]) for c, vs in entry["voxels"].items() for v in vs or []]
    assert len(entry["voxels"]["unobserved"]) >= 300
    over = {v for v, _ in flagged}
    below = [(tuple(v), PALETTE[gt[tuple(v)]]) for v in np.argwhere(gt != FREE).tolist() if tuple(v) not in over]
    ijk = np.array([v for v, _ in below + flagged], int)  # the class colours, the flagged voxels' colour drawn over them
    colors = np.array([c for _, c in below + flagged], np.uint8)
    drawn, expected = panel_and_expected(png, "3d/gt", ijk, colors)
    h, w = drawn.shape[:2]
    painted = expected.any(axis=2)
    caption = np.zeros_like(painted)
    caption[: h // 8, : w // 2] = True  # the caption's corner
    caption[[0, -1], :] = caption[:, [0, -1]] = True  # the thin frame between views
    audit_rgb = np.array(list(AUDIT_COLORS.values()), int)
    shows_audit = (np.abs(drawn[..., None, :].astype(int) - audit_rgb[None, None]).max(axis=3) <= 1).any(axis=2)
    assert (shows_audit & ~caption).sum() > 200  # the audit is visible
    same = (np.abs(drawn.astype(int) - expected.astype(int)).max(axis=2) <= 1) | caption | ~painted
    bad = np.argwhere(~same)
    assert same.all(), (len(bad), bad.min(0), bad.max(0))


def test_a_session_takes_an_audit_list_and_names_an_unknown_check():
    from occviz.sessions import SessionError, parse_session

    base = '[select]\nscenes = ["scene-0001"]\n[view]\nbackend = "rerun"\n'
    s = parse_session(base + 'audit = ["missing", "trail"]\n', "s.toml")
    assert s.audit == ("missing", "trail")
    with pytest.raises(SessionError, match=r"s.toml: view.audit = 'ghosts' is not one of missing, unsupported"):
        parse_session(base + 'audit = ["missing", "ghosts"]\n', "s.toml")


def test_audit_colours_are_apart_from_the_classes_errors_and_each_other():
    import itertools

    from occviz.layers.frame import ERROR_COLORS
    from test_error_colours import CVD, ciede2000, seen

    for check, rgb in AUDIT_COLORS.items():
        for other in [*PALETTE, *ERROR_COLORS.values()]:
            assert ciede2000(seen(rgb, "normal"), seen(other, "normal")) >= 20, (check, other)
    for vision in CVD:
        for (a, x), (b, y) in itertools.combinations(AUDIT_COLORS.items(), 2):
            assert ciede2000(seen(x, vision), seen(y, vision)) >= 14, (vision, a, b)


@pytest.mark.slow  # audits a scene and draws or records it
def test_a_rerun_session_with_an_audit_records_it_with_a_view(planted, tmp_path):
    from rrdutil import Layout, Recording

    from occviz.sessions import parse_session, run_session

    root, tokens = planted
    text = (f'[data]\nsource = "folder"\ndataroot = "{root}"\n[select]\nscenes = ["scene-0001"]\n[model]\nenabled = false\n'
            f'[view]\nbackend = "rerun"\nlayers = ["gt"]\naudit = ["unobserved"]\n[output]\ndir = "{tmp_path / "out"}"\n')
    [path] = run_session(parse_session(text, "audit.toml"))
    rec = Recording(path)
    assert {p for p in rec.paths if p.startswith("world/ego/audit/")} == {"world/ego/audit/unobserved"}  # the layer list does not hide it
    rows = dict(rec.rows("world/ego/audit/unobserved", "VoxelGridMap:voxel_indices"))
    arr = read(root, "scene-0001", tokens[1])
    want = np.argwhere((arr["semantics"] != FREE) & (arr["mask_lidar"] == 0) & (arr["mask_camera"] == 0))
    assert set(map(tuple, np.asarray(rows[1]).reshape(-1, 3).tolist())) == set(map(tuple, want.tolist()))
    layout = Layout(path)
    views = [layout.view(v) for v in layout.entities if v.startswith("view/")]
    assert any(name == "Audit" and "world/ego/audit/**" in " ".join(contents) for name, _, contents in views)


def test_the_viser_page_shows_the_audit_with_a_checkbox_per_check(planted):
    from occviz.pipeline.audit import scene_audits
    from occviz.pipeline.show import viser_app
    from occviz.sinks.viser.probe import ViserProbe

    root, tokens = planted
    ds = NuScenes(root)
    audits = scene_audits(ds, ["scene-0001"], ("unobserved", "mask_camera"), progress=False)
    app = viser_app(ds, "scene-0001", None, port=0, start=1, stop=2, audits=audits)
    app.serve()
    try:
        with ViserProbe("127.0.0.1", app.server.get_port()) as probe:
            arr = read(root, "scene-0001", tokens[1])
            want = int(((arr["semantics"] != FREE) & (arr["mask_lidar"] == 0) & (arr["mask_camera"] == 0)).sum())
            assert probe.wait_for(lambda p: (n := p.nodes.get("/audit/unobserved")) is not None and n.instances == want, 60)
            labels = {g.label for g in probe.gui.values()}
            assert {"audit: label outside both masks", "audit: mask_camera vs the rule"} <= labels
            assert "audit: LiDAR hit, labelled free" not in labels  # a check not asked for has no checkbox
    finally:
        app.stop()

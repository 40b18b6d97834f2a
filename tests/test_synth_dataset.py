"""The synthetic generator's output, read back from disk the way a user's reader would.

One small dataset (2 scenes x 3 keyframes: a day training scene and a night validation scene) is
generated per module run.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from occmodel import geometry as G
from occmodel.classes import FREE, NUM_SEMANTIC
from occmodel.data.synth import frames as F
from occmodel.data.synth import generate, materials
from occmodel.data.synth.plan import plan_scenes

SEED, SCENES, FRAMES = 3, 2, 2
TABLES = ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
          "category", "attribute", "visibility", "instance", "sample_annotation", "map")
HEX32 = re.compile(r"^[0-9a-f]{32}$")


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synth") / "ds", scenes=SCENES, frames=FRAMES, seed=SEED, progress=False)


@pytest.fixture(scope="module")
def db(root):
    tabs = {n: json.loads((root / "v1.0-mini" / f"{n}.json").read_text()) for n in TABLES}
    index = {n: {r["token"]: r for r in t} for n, t in tabs.items() if n not in ("category",)}
    ann = json.loads((root / "annotations.json").read_text())
    return tabs, index, ann


CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes-real" / "v1.0-mini"


def _channel(index, r) -> str:
    return index["sensor"][index["calibrated_sensor"][r["calibrated_sensor_token"]]["sensor_token"]]["channel"]


def _frames(db):
    """(scene record, [(sample, lidar sample_data, CAM_FRONT sample_data), ...]) in time order."""
    tabs, index, _ = db
    sd = {}
    for r in tabs["sample_data"]:
        ch = _channel(index, r)
        if r["is_key_frame"] and ch in ("LIDAR_TOP", "CAM_FRONT"):
            sd[(r["sample_token"], "pcd" if ch == "LIDAR_TOP" else "jpg")] = r
    for scene in tabs["scene"]:
        out, tok = [], scene["first_sample_token"]
        while tok:
            s = index["sample"][tok]
            out.append((s, sd[(tok, "pcd")], sd[(tok, "jpg")]))
            tok = s["next"]
        yield scene, out


# --- (d) layout ---------------------------------------------------------------------------------
def test_every_table_file_and_record_is_well_formed(root, db):
    tabs, index, ann = db
    for name in ("category", "attribute", "visibility", "instance", "sample_annotation"):
        assert tabs[name], name  # the boxes (tests/test_synth_v4_boxes.py checks them)
    assert len(tabs["scene"]) == SCENES and len(tabs["sample"]) == SCENES * FRAMES
    # Six cameras and LIDAR_TOP per keyframe, and nine LiDAR sweeps between two keyframes.
    n_sd = 7 * SCENES * FRAMES + 9 * SCENES * (FRAMES - 1)
    assert len(tabs["sample_data"]) == len(tabs["ego_pose"]) == n_sd
    assert sorted(r["channel"] for r in tabs["sensor"]) == sorted(CAMS + ("LIDAR_TOP",))
    for name, records in tabs.items():
        for r in records:
            # nuScenes' visibility tokens are its four levels' numbers, "1" ... "4".
            assert HEX32.match(r["token"]) or (name == "visibility" and r["token"] in ("1", "2", "3", "4")), (name, r["token"])
    assert all("data" not in s for s in tabs["sample"])  # the raw table has no "data" field
    assert [s["name"] for s in tabs["scene"]] == ["scene-0001", "scene-0002"]
    for r in tabs["sample_data"]:
        assert r["ego_pose_token"] in index["ego_pose"]
        assert r["calibrated_sensor_token"] in index["calibrated_sensor"]
        ch = _channel(index, r)
        folder = "samples" if r["is_key_frame"] else "sweeps"
        assert r["is_key_frame"] is True or ch == "LIDAR_TOP"  # no camera sweeps are written
        if r["fileformat"] == "jpg":
            assert (r["height"], r["width"]) == (900, 1600)
            assert r["filename"].startswith(f"samples/{ch}/") and r["filename"].endswith(".jpg")
            assert f"__{ch}__" in r["filename"]
        else:
            assert r["fileformat"] == "pcd" and (r["height"], r["width"]) == (0, 0)
            assert r["filename"].startswith(f"{folder}/LIDAR_TOP/") and r["filename"].endswith(".pcd.bin")
        log = index["log"][index["scene"][index["sample"][r["sample_token"]]["scene_token"]]["log_token"]]
        assert Path(r["filename"]).name.startswith(log["logfile"] + "__")
        assert str(r["timestamp"]) in r["filename"]
    # The devkit needs every log reachable from a map record.
    assert sorted(t for m in tabs["map"] for t in m["log_tokens"]) == sorted(index["log"])


def test_files_named_by_the_tables_exist_with_the_right_format(root, db):
    tabs, _, ann = db
    for r in tabs["sample_data"]:
        path = root / r["filename"]
        assert path.is_file(), r["filename"]
        if r["fileformat"] == "pcd":
            assert path.stat().st_size % 20 == 0 and path.stat().st_size > 20 * 10000
            pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
            assert np.isfinite(pts).all()
            assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))
            assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 255
            assert np.linalg.norm(pts[:, :3], axis=1).max() <= 70.2
        else:
            img = cv2.imread(str(path))
            assert img is not None and img.shape == (900, 1600, 3)
    on_disk = {str(p.relative_to(root)) for d in ("samples", "sweeps") for p in (root / d).rglob("*") if p.is_file()}
    assert on_disk == {r["filename"] for r in tabs["sample_data"]}  # every file has its row, and back
    for scene_name, samples in ann["scene_infos"].items():
        for info in samples.values():
            with np.load(root / info["gt_path"]) as z:
                assert sorted(z.files) == ["mask_camera", "mask_lidar", "semantics"]
                for key in z.files:
                    assert z[key].dtype == np.uint8 and z[key].shape == (200, 200, 16)
                assert z["semantics"].max() <= FREE
                assert set(np.unique(z["mask_lidar"])) <= {0, 1} and set(np.unique(z["mask_camera"])) <= {0, 1}
                assert z["mask_lidar"].sum() > 10000 and z["mask_camera"].sum() > 5000
            assert sorted(info["camera_sensor"]) == sorted(CAMS)
            for c in info["camera_sensor"].values():
                assert (root / c["img_path"]).is_file()


def test_chains_timestamps_and_sensor_rig(db):
    tabs, index, ann = db
    for scene, frames in _frames(db):
        assert len(frames) == scene["nbr_samples"] == FRAMES
        assert frames[0][0]["prev"] == "" and frames[-1][0]["next"] == ""
        assert frames[-1][0]["token"] == scene["last_sample_token"]
        ts = [s["timestamp"] for s, _, _ in frames]
        assert all(480_000 < b - a < 520_000 for a, b in zip(ts, ts[1:]))  # 2 Hz keyframes
        for ch in (1, 2):
            chain = [f[ch] for f in frames]
            if ch == 2:  # the camera chain holds keyframes only; the LiDAR's has the sweeps between
                assert chain[0]["prev"] == "" and chain[-1]["next"] == ""
                assert all(a["next"] == b["token"] and b["prev"] == a["token"] for a, b in zip(chain, chain[1:]))
        for s, lid, cam in frames:
            assert lid["timestamp"] == s["timestamp"]
            # CAM_FRONT fires ~35 ms before the LiDAR keyframe's timestamp (the real keyframe: 35.5 ms).
            assert -37_000 <= cam["timestamp"] - lid["timestamp"] <= -34_000
            p_l, p_c = index["ego_pose"][lid["ego_pose_token"]], index["ego_pose"][cam["ego_pose_token"]]
            assert p_l["timestamp"] == lid["timestamp"] and p_c["timestamp"] == cam["timestamp"]
            assert np.hypot(*p_l["translation"][:2]) > 100  # global frame, like real logs
            assert 0.0 < np.linalg.norm(np.subtract(p_c["translation"], p_l["translation"])) < 0.4  # ego moved (<= 10 m/s, 35 ms)
    sensors = {r["token"]: r for r in tabs["sensor"]}
    for cs in tabs["calibrated_sensor"]:
        ch = sensors[cs["sensor_token"]]["channel"]
        if ch == "LIDAR_TOP":
            assert np.allclose(cs["translation"], [0.94, 0.0, 1.84], atol=0.02)
            assert np.allclose(np.abs(cs["rotation"]), [0.7071, 0, 0, 0.7071], atol=0.01)
            assert cs["camera_intrinsic"] == []
            # Sensor x points to the ego's right.
            assert np.allclose(G.quat_to_matrix(cs["rotation"]) @ [1, 0, 0], [0, -1, 0], atol=0.02)
        elif ch == "CAM_FRONT":  # the other five: test_six_cameras_follow_the_real_rig_and_firing_order
            assert np.allclose(cs["translation"], [1.70, 0.016, 1.51], atol=0.02)
            R = G.quat_to_matrix(cs["rotation"])
            assert np.allclose(R @ [0, 0, 1], [1, 0, 0], atol=0.02) and np.allclose(R @ [1, 0, 0], [0, -1, 0], atol=0.02)
            K = np.array(cs["camera_intrinsic"])
            assert abs(K[0, 0] - 1266.4) < 5 and abs(K[0, 2] - 816.3) < 5 and abs(K[1, 2] - 491.5) < 5


def test_lidar_sweeps_chain_between_keyframes_at_20_hz_with_ego_motion(db):
    tabs, index, _ = db
    sd = index["sample_data"]
    for scene, frames in _frames(db):
        chain, tok = [], frames[0][1]["token"]
        while tok:
            chain.append(sd[tok])
            tok = sd[tok]["next"]
        assert chain[0]["prev"] == "" and all(b["prev"] == a["token"] for a, b in zip(chain, chain[1:]))
        assert [r["token"] for r in chain if r["is_key_frame"]] == [f[1]["token"] for f in frames]
        assert len(chain) == 10 * (FRAMES - 1) + 1  # nine sweeps between two keyframes
        ts = [r["timestamp"] for r in chain]
        assert all(45_000 < b - a < 55_000 for a, b in zip(ts, ts[1:]))  # 20 Hz
        samples = [f[0]["token"] for f in frames]
        for r in chain:
            assert _channel(index, r) == "LIDAR_TOP" and r["ego_pose_token"] == r["token"]
            pose = index["ego_pose"][r["ego_pose_token"]]
            assert pose["timestamp"] == r["timestamp"]
            if not r["is_key_frame"]:
                # nuScenes links a sweep to the next keyframe's sample, as the real tables do.
                nxt = next(t for t in samples if index["sample"][t]["timestamp"] > r["timestamp"])
                assert r["sample_token"] == nxt
        moved = [np.linalg.norm(np.subtract(index["ego_pose"][b["token"]]["translation"],
                                            index["ego_pose"][a["token"]]["translation"])) for a, b in zip(chain, chain[1:])]
        assert min(moved) > 0.1 and max(moved) < 1.0  # 4-10 m/s over 50 ms


def test_six_cameras_follow_the_real_rig_and_firing_order(db):
    if not (REAL / "sample_data.json").is_file():
        pytest.skip("the real nuScenes keyframe is not here (../shared/data/nuscenes-real)")
    real = {n: json.loads((REAL / f"{n}.json").read_text()) for n in ("sample_data", "calibrated_sensor", "sensor")}
    rsensor = {r["token"]: r["channel"] for r in real["sensor"]}
    rcs = {r["token"]: r for r in real["calibrated_sensor"]}
    rsd = {rsensor[rcs[r["calibrated_sensor_token"]]["sensor_token"]]: r for r in real["sample_data"]}
    real_off = {ch: rsd[ch]["timestamp"] - rsd["LIDAR_TOP"]["timestamp"] for ch in CAMS}
    tabs, index, _ = db
    by_sample: dict = {}
    for r in tabs["sample_data"]:
        if r["is_key_frame"]:
            by_sample.setdefault(r["sample_token"], {})[_channel(index, r)] = r
    for rows in by_sample.values():
        assert sorted(rows) == sorted(CAMS + ("LIDAR_TOP",))
        for ch in CAMS:
            off = rows[ch]["timestamp"] - rows["LIDAR_TOP"]["timestamp"]
            assert abs(off - real_off[ch]) <= 500, (ch, off, real_off[ch])
            cs = index["calibrated_sensor"][rows[ch]["calibrated_sensor_token"]]
            real_cs = rcs[rsd[ch]["calibrated_sensor_token"]]
            assert np.allclose(cs["translation"], real_cs["translation"], atol=0.011)
            R, R_real = G.quat_to_matrix(cs["rotation"]), G.quat_to_matrix(real_cs["rotation"])
            assert np.degrees(np.arccos(np.clip((np.trace(R.T @ R_real) - 1) / 2, -1, 1))) < 1.0
            K, K_real = np.array(cs["camera_intrinsic"]), np.array(real_cs["camera_intrinsic"])
            assert np.allclose(K, K_real, atol=3.5)
        # Firing order as in the real keyframe.
        assert sorted(CAMS, key=lambda c: rows[c]["timestamp"]) == sorted(CAMS, key=lambda c: real_off[c])
    back = [index["calibrated_sensor"][r["calibrated_sensor_token"]] for r in tabs["sample_data"]
            if _channel(index, r) == "CAM_BACK"]
    assert all(abs(c["camera_intrinsic"][0][0] - 809.2) < 4 for c in back)  # the wide rear lens


def test_occ3d_annotations_match_the_tables(db):
    tabs, index, ann = db
    assert ann["train_split"] == ["scene-0001"] and ann["val_split"] == ["scene-0002"]
    for scene, frames in _frames(db):
        infos = ann["scene_infos"][scene["name"]]
        assert list(infos) == [s["token"] for s, _, _ in frames]  # ordered by time
        for k, (s, lid, cam) in enumerate(frames):
            info = infos[s["token"]]
            assert info["timestamp"] == s["timestamp"]
            assert info["gt_path"] == f"gts/{scene['name']}/{s['token']}/labels.npz"
            assert info["prev"] == (frames[k - 1][0]["token"] if k else "EOF")
            assert info["next"] == (frames[k + 1][0]["token"] if k + 1 < len(frames) else "EOF")
            pose = index["ego_pose"][lid["ego_pose_token"]]
            assert info["ego_pose"] == {"translation": pose["translation"], "rotation": pose["rotation"]}
            c = info["camera_sensor"]["CAM_FRONT"]
            cs = index["calibrated_sensor"][cam["calibrated_sensor_token"]]
            assert c["img_path"] == cam["filename"] and c["intrinsics"] == cs["camera_intrinsic"]
            assert c["extrinsic"] == {"translation": cs["translation"], "rotation": cs["rotation"]}
            cpose = index["ego_pose"][cam["ego_pose_token"]]
            assert c["ego_pose"] == {"translation": cpose["translation"], "rotation": cpose["rotation"]}


def test_night_scene_is_described_and_darker(root, db):
    tabs, _, _ = db
    day, night = tabs["scene"]
    assert night["description"].startswith("Night,") and not day["description"].startswith("Night")
    means = []
    for scene, frames in _frames(db):
        img = cv2.imread(str(root / frames[0][2]["filename"]))
        means.append(img.mean())
    assert means[1] < 0.45 * means[0]


# --- (a), (b): consistency between LiDAR, labels and image ---------------------------------------
def _consistency(root, db):
    tabs, index, ann = db
    plans = plan_scenes(SEED, SCENES, FRAMES)
    keyed = {(r["sample_token"], _channel(index, r)): r for r in tabs["sample_data"] if r["is_key_frame"]}
    out = {}
    for (scene, frames), plan in zip(_frames(db), plans):
        sc = F.make_scene(SEED, plan, FRAMES)
        label_hits = label_total = 0
        color = {ch: [0, 0] for ch in CAMS}
        depth = {ch: [] for ch in CAMS}
        for k, (s, lid, _) in enumerate(frames):
            pts = np.fromfile(root / lid["filename"], dtype=np.float32).reshape(-1, 5)
            sw = F.sweep(sc, k)
            assert np.array_equal(sw.points, pts)  # the internal API reproduces the file
            cs_l = index["calibrated_sensor"][lid["calibrated_sensor_token"]]
            l2e = G.make_transform(cs_l["translation"], cs_l["rotation"])
            with np.load(root / ann["scene_infos"][scene["name"]][s["token"]]["gt_path"]) as z:
                sem = z["semantics"]
            # (a) Nudge each return 5 cm further along its ray, into the surface it hit: a return
            # on a voxel face then counts for the voxel behind the face, not the free one before it.
            pe = G.transform_points(l2e, pts[:, :3])
            ray = pe - l2e[:3, 3]
            ray /= np.linalg.norm(ray, axis=1, keepdims=True)
            ijk, inside = G.points_to_voxels(pe + 0.05 * ray)
            lab = sem[ijk[inside, 0], ijk[inside, 1], ijk[inside, 2]]
            label_hits += int((lab == sw.cls[inside]).sum())
            label_total += int(inside.sum())
            # (b) Into every camera by the devkit chain from the tables' values (each camera at its
            # own timestamp and ego pose), then the nearest class colour.
            pose = lambda tok: G.make_transform(index["ego_pose"][tok]["translation"], index["ego_pose"][tok]["rotation"])
            for ch in CAMS:
                cam = keyed[(s["token"], ch)]
                cs_c = index["calibrated_sensor"][cam["calibrated_sensor_token"]]
                T = G.lidar_to_camera(l2e, pose(lid["ego_pose_token"]), pose(cam["ego_pose_token"]),
                                      G.make_transform(cs_c["translation"], cs_c["rotation"]))
                proj = G.project_to_image(G.transform_points(T, pts[:, :3]), np.array(cs_c["camera_intrinsic"]), (900, 1600))
                img = cv2.cvtColor(cv2.imread(str(root / cam["filename"])), cv2.COLOR_BGR2RGB)
                uv = np.floor(proj.uv).astype(int)
                got = materials.nearest_class(img[uv[:, 1], uv[:, 0]])
                color[ch][0] += int((got == sw.cls[proj.index]).sum())
                color[ch][1] += len(proj.index)
                # The image's own depth where each return lands, against the return's depth.
                ts, _, image, dmap = F.render_camera(sc, k, ch, with_depth=True)
                assert ts == cam["timestamp"] and np.abs(image.astype(int) - img).mean() < 3  # the file is this render
                pc = G.transform_points(T, pts[proj.index, :3])
                depth[ch].append(np.abs(dmap[uv[:, 1], uv[:, 0]] - pc[:, 2]))
        # The sweeps after the first keyframe: the files are what the internal API makes.
        for sim in F.sweeps(sc, 0):
            path = root / f"sweeps/LIDAR_TOP/{plan.logfile}__LIDAR_TOP__{sim.ts}.pcd.bin"
            assert np.array_equal(np.fromfile(path, dtype=np.float32).reshape(-1, 5), sim.points)
        out[scene["name"]] = (label_hits / label_total, color, plan.night, label_total,
                              {ch: np.concatenate(v) for ch, v in depth.items()})
    return out


@pytest.fixture(scope="module")
def consistency(root, db):
    return _consistency(root, db)


def test_lidar_returns_land_in_voxels_of_the_class_they_hit(consistency):
    for name, (rate, _, _, n, _) in consistency.items():
        assert n > 20000
        assert rate >= 0.97, f"{name}: {rate:.4f} of in-grid returns in a voxel of their class"


def test_lidar_returns_project_onto_pixels_of_their_class_colour_in_all_six_cameras(consistency):
    day = [(name, r[1]) for name, r in consistency.items() if not r[2]]
    assert day
    for name, color in day:
        for ch, (hits, n) in color.items():
            # The real keyframe projects 3,053-4,820 points per camera (nuscenes-real/SOURCE.md);
            # the synthetic LiDAR has 32 beams like it, so each camera gets a comparable share.
            assert n > 1500 * FRAMES, (ch, n)
            # CAM_FRONT as before. The other cameras look across the verges and sidewalks beside the
            # car, where sunlit dry patches in the grass and bright paving sit nearest other classes'
            # colours (measured: the misses are lit ground 6-9 m away, not shade or misplacement;
            # the geometry itself is checked by the depth test below).
            floor = 0.90 if ch == "CAM_FRONT" else 0.75
            assert hits / n >= floor, f"{name} {ch}: {hits / n:.4f} of projected returns on a pixel of their class colour"


def test_every_camera_image_shows_each_lidar_return_at_its_depth(consistency):
    # The devkit chain (each camera at its own timestamp and ego pose, from the tables) puts every
    # return on a pixel whose rendered depth is the return's: the rig, poses and images agree.
    # Misses are silhouette edges and agents that moved in the 0.5-43 ms between LiDAR and camera.
    for name, (*_, errs) in consistency.items():
        for ch, err in errs.items():
            assert np.median(err) < 0.05, (name, ch, np.median(err))
            assert (err < 0.5).mean() >= 0.88, (name, ch, (err < 0.5).mean())


def test_labels_hold_the_street_classes(root, db):
    _, _, ann = db
    counts = np.zeros(18, np.int64)
    for samples in ann["scene_infos"].values():
        for info in samples.values():
            with np.load(root / info["gt_path"]) as z:
                counts += np.bincount(z["semantics"].reshape(-1), minlength=18)
    present = {i for i in range(NUM_SEMANTIC) if counts[i] > 0}
    # Ground, buildings, vegetation and cars always; most of the 17 classes in two scenes.
    assert {4, 11, 13, 14, 15, 16} <= present
    assert len(present) >= 12, present


# --- (c) determinism ----------------------------------------------------------------------------
def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_bytes_whatever_the_worker_count(root, tmp_path):
    again = generate(tmp_path / "again", scenes=SCENES, frames=FRAMES, seed=SEED, progress=False, workers=1)
    a, b = _tree(root), _tree(again)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def test_different_seed_gives_different_data(root, tmp_path):
    other = generate(tmp_path / "other", scenes=1, frames=1, seed=SEED + 1, progress=False)
    a, b = _tree(root), _tree(other)
    assert not set(a) & {k for k in b if k.startswith("samples/")}  # other timestamps, other names
    pcd_a = next(v for k, v in sorted(a.items()) if k.endswith(".pcd.bin"))
    pcd_b = next(v for k, v in sorted(b.items()) if k.endswith(".pcd.bin"))
    assert pcd_a != pcd_b


def test_refuses_a_folder_that_is_not_empty(root):
    with pytest.raises(FileExistsError, match="not empty"):
        generate(root, scenes=1, frames=1, seed=0, progress=False)


@pytest.mark.parametrize("kwargs", [{"scenes": 0}, {"frames": -1}, {"seed": -2}, {"scenes": 1.5}])
def test_rejects_bad_arguments(tmp_path, kwargs):
    with pytest.raises(ValueError):
        generate(tmp_path / "x", **({"scenes": 1, "frames": 1, "seed": 0, "progress": False} | kwargs))


# --- the reader on this output -------------------------------------------------------------------
def test_the_reader_reads_six_cameras_and_the_sweeps_which_land_on_the_keyframe_s_surfaces(root):
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(root)
    scene = ds.scenes[0]
    tok = ds.sample_tokens(scene.token)[1]  # the second keyframe: nine sweeps before it
    f = ds.frame(tok, sweeps=9)
    assert sorted(f.cameras) == sorted(CAMS)
    assert all(v.image.shape == (900, 1600, 3) for v in f.cameras.values())
    assert abs(f.cameras["CAM_BACK"].intrinsics[0, 0] - 809.2) < 4  # the wide rear lens
    assert len(f.sweeps) == 9 and all(not s.is_key_frame and s.path.startswith("sweeps/") for s in f.sweeps)
    # Each sweep, moved into the keyframe's ego frame through its own ego pose, lands on the keyframe's
    # labelled surfaces: above the ground (z > 0.3 m, where a wrong pose shows), a return on the
    # static world nudged 5 cm along its ray falls in an occupied voxel. (Returns from moving agents
    # do not: they moved in the 0.05-0.45 s since; the internal API says which returns those are.)
    plan = plan_scenes(SEED, SCENES, FRAMES)[0]
    sc = F.make_scene(SEED, plan, FRAMES)
    agents = np.unique(np.concatenate([a.parts.obj for a in sc.world.agents]))
    sims = {s.ts: s for s in F.sweeps(sc, 0)}
    occ = f.gt.semantics != FREE
    to_key = G.invert(f.ego_to_global_lidar)

    def on_surfaces(points, T):
        p = G.transform_points(T, points[:, :3].astype(np.float64))
        ray = p - T[:3, 3]
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        ijk, inside = G.points_to_voxels(p + 0.05 * ray)
        up = inside & (p[:, 2] > 0.3)
        return occ[ijk[up, 0], ijk[up, 1], ijk[up, 2]].mean(), int(up.sum())

    for sw in f.sweeps:
        sim = sims[sw.timestamp]
        assert np.array_equal(sim.points, sw.points)
        static = ~np.isin(sim.point_obj, agents)
        rate, n = on_surfaces(sw.points[static], to_key @ sw.ego_to_global @ sw.lidar_to_ego)
        assert n > 2000 and rate >= 0.95, (sw.timestamp, n, rate)
    # The oldest sweep read as if taken at the keyframe's pose misses them: the ego moved 2-5 m.
    oldest = f.sweeps[-1]
    rate, _ = on_surfaces(oldest.points[~np.isin(sims[oldest.timestamp].point_obj, agents)], f.lidar_to_ego)
    assert rate < 0.8

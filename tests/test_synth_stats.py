"""occmodel.data.stats and `occviz stats`: figures of hand-built label volumes, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from occmodel.data import stats as S
from occmodel.data.synth.generate import npz_bytes
from conftest import run_cli

REPO = Path(__file__).resolve().parents[1]


def _dataset(tmp_path: Path, volumes) -> Path:
    root = tmp_path / "ds"
    infos = {}
    for n, (sem, ml, mc) in enumerate(volumes):
        rel = f"gts/scene-0001/tok{n}/labels.npz"
        (root / rel).parent.mkdir(parents=True)
        (root / rel).write_bytes(npz_bytes(semantics=sem, mask_lidar=ml, mask_camera=mc))
        infos[f"tok{n}"] = {"gt_path": rel}
    (root / "annotations.json").write_text(json.dumps({"scene_infos": {"scene-0001": infos}}))
    return root


def _volume():
    sem = np.full((200, 200, 16), 17, np.uint8)
    sem[:, :, 2] = 11  # a road layer: 40,000 driveable_surface voxels
    sem[50, 50, 3:8] = 16  # a 5-voxel tree trunk
    mc = np.zeros_like(sem)
    mc[100:110, 100:110, 2:4] = 1  # 100 road voxels and 100 free ones
    mc[50, 50, 3:5] = 1  # 2 vegetation voxels
    ml = np.zeros_like(sem)
    ml[:, :, 2:5] = 1  # 120,000 voxels
    return sem, ml, mc


def test_figures_of_a_hand_built_frame(tmp_path):
    st = S.of_dataset(_dataset(tmp_path, [_volume(), _volume()]))
    assert st.frames == 2
    assert st.counts == {"occupied": 40_005, "occupied_in_camera": 102, "mask_camera": 202,
                         "mask_lidar": 120_000, "driveable_in_camera": 100}
    assert np.isclose(st.class_share[11], 100 / 102) and np.isclose(st.class_share[16], 2 / 102)
    assert st.z_profile[2] == 40_000 and st.z_profile[3] == 1 and st.z_profile[8] == 0


def test_the_real_frame_s_figures_match_its_source_md(real_labels_path):
    # ../shared/data/occ3d-real/SOURCE.md: 39,092 occupied, 22,864 inside mask_camera, 43,355 and 56,601.
    st = S.real_frame(real_labels_path)
    assert {k: st.counts[k] for k in S.REAL_SOURCE_FIGURES} == S.REAL_SOURCE_FIGURES
    assert S.real_frame(None).counts["occupied"] == 39_092  # without the file: SOURCE.md's figures


def _cli(*args):
    return run_cli("occviz", "stats", *args, cwd=REPO)


def test_the_command_prints_the_table(tmp_path):
    r = _cli("--dataroot", str(_dataset(tmp_path, [_volume()])))
    assert r.returncode == 0, r.stderr
    assert "| occupied voxels | 39,092 | 40,005 | 1.02 |" in r.stdout
    # Beside Occ3D's train-split means (../shared/notes/occ3d-statistics.md: 31,170 occupied per frame,
    # 19,531 of them inside mask_camera, 86,808 voxels in it; driveable_surface 32.0 % of the in-mask
    # occupied, vegetation 21.2 %), with the ratio and the bound the embedded set is held to.
    assert "| occupied voxels | 31,170 | 40,005 | 1.28 | yes |" in r.stdout
    assert "| occupied and camera-visible | 19,531 | 102 | 0.01 | no (bound 1.5x) |" in r.stdout
    assert "| camera-visible (mask_camera) | 86,808 | 202 | 0.00 | no (bound 1.5x) |" in r.stdout
    assert "| share of occupied that is camera-visible | 63 % | 0 % | 0.00 | no (at least 50 %) |" in r.stdout
    # 100 of 102 in-mask voxels are road (98.04 % against 32.01 %), 2 are vegetation (1.96 % against 21.19 %).
    assert "| in-mask share: driveable_surface | 32.01 % | 98.04 % | 3.06 | no (bound 1.5x) |" in r.stdout
    assert "| in-mask share: vegetation | 21.19 % | 1.96 % | 0.09 | no (bound 1.5x) |" in r.stdout
    assert "| in-mask share: bicycle | 0.03 % | 0.00 % | 0.00 | no (absent) |" in r.stdout  # below 0.1 %: present or not


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    r = _cli("--dataroot", str(tmp_path))
    assert r.returncode == 2 and "annotations.json" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    root = _dataset(tmp_path, [_volume()])
    (root / "annotations.json").write_text(json.dumps({"scene_infos": {"s": {"t": {"gt_path": "../../etc/passwd"}}}}))
    r = _cli("--dataroot", str(root))
    assert r.returncode == 2 and "leaves the dataset folder" in r.stderr and "Traceback" not in r.stderr

"""The reader on one real Occ3D-nuScenes frame (sample 29796060110c4163b07f06eff4af0753)."""

import shutil

import cv2
import numpy as np
import pytest

from occmodel.classes import CLASS_INDEX, FREE
from occmodel.runtime.errors import DataError
from occmodel.data.occ3d import Occ3D, load_labels
from occmodel.geometry import VOXEL_SIZE, voxel_centers

from conftest import REAL_TOKEN


def test_real_frame_loads_with_the_published_counts(real_labels_path):
    gt = load_labels(real_labels_path)
    assert gt.semantics.dtype == np.uint8 and gt.semantics.shape == (200, 200, 16)
    assert gt.mask_camera.dtype == bool and gt.mask_lidar.dtype == bool
    assert int((gt.semantics != FREE).sum()) == 39092
    # The camera sees a subset of what the LiDAR observed in Occ3D's ray casting.
    assert not (gt.mask_camera & ~gt.mask_lidar).any()


def test_real_cars_are_car_sized(real_labels_path):
    """Connected components of class car in bird's-eye view are about 5 x 2.5 m: proves the [x,y,z]
    indexing and the 0.4 m voxel size are read right (a transposed or flattened read breaks this)."""
    gt = load_labels(real_labels_path)
    bev = (gt.semantics == CLASS_INDEX["car"]).any(axis=2).astype(np.uint8)
    n, lab = cv2.connectedComponents(bev, connectivity=8)
    sizes = []
    for i in range(1, n):
        cells = np.argwhere(lab == i).astype(np.float32)
        if len(cells) < 20:  # partly seen cars at the edge of the grid
            continue
        _, (a, b), _ = cv2.minAreaRect(cells)
        sizes.append(((max(a, b) + 1) * VOXEL_SIZE, (min(a, b) + 1) * VOXEL_SIZE))
    assert len(sizes) >= 3
    length, width = np.median(np.array(sizes), axis=0)
    assert 4.0 <= length <= 6.0 and 1.8 <= width <= 3.2, sizes


def test_real_ground_is_near_zero_height(real_labels_path):
    """driveable_surface voxels sit at the ground: centres from the documented formula are near z=0."""
    gt = load_labels(real_labels_path)
    road = np.argwhere(gt.semantics == CLASS_INDEX["driveable_surface"])
    z = voxel_centers(road)[:, 2]
    assert -1.0 < np.median(z) < 0.6


def test_gts_layout_and_three_file_layout_agree(real_labels_path, tmp_path):
    new = tmp_path / "new" / "gts" / "scene-0001" / REAL_TOKEN
    new.mkdir(parents=True)
    shutil.copy(real_labels_path, new / "labels.npz")
    old = tmp_path / "old" / "gts" / "scene-0001" / REAL_TOKEN
    old.mkdir(parents=True)
    with np.load(real_labels_path) as z:
        for key in ("semantics", "mask_lidar", "mask_camera"):
            np.savez_compressed(old / f"{key}.npz", z[key])
    a = Occ3D(tmp_path / "new").load("scene-0001", REAL_TOKEN)
    b = Occ3D(tmp_path / "old" / "gts").load("scene-0001", REAL_TOKEN)
    for key in ("semantics", "mask_lidar", "mask_camera"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert Occ3D(tmp_path / "new").load("scene-0001", "0" * 32) is None


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"semantics": np.zeros((200, 200, 16), np.uint8)}, "missing mask_lidar, mask_camera"),
        ({k: np.zeros((200, 200, 8), np.uint8) for k in ("semantics", "mask_lidar", "mask_camera")}, "has shape (200, 200, 8)"),
    ],
)
def test_bad_labels_give_one_clear_error(tmp_path, arrays, message):
    path = tmp_path / "labels.npz"
    np.savez(path, **arrays)
    with pytest.raises(DataError) as e:
        load_labels(path, shown="gts/s/t/labels.npz")
    assert message in str(e.value) and "gts/s/t/labels.npz" in str(e.value)


def test_corrupt_labels_file(tmp_path):
    path = tmp_path / "labels.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="not a readable Occ3D labels file"):
        load_labels(path)

"""The trainval-size table generator of ``occviz bench tables`` writes tables the reader reads
with nuScenes' rates (a tiny scale here; the benchmark itself is not timed in tests)."""

from occmodel.data.nuscenes import NuScenes
from occviz.bench.tables import generate_tables


def test_generated_tables_have_nuscenes_rates_and_read_back(tmp_path):
    counts = generate_tables(tmp_path, scale=2 / 850, progress=None)
    # 20 s scenes: LIDAR_TOP at 20 Hz, six cameras at 12 Hz, five radars at 13 Hz; a keyframe every 0.5 s
    assert counts["scene"] == 2 and counts["sample"] == 2 * 40
    assert counts["sample_data"] == counts["ego_pose"] == 2 * (400 + 6 * 240 + 5 * 260)
    ds = NuScenes(tmp_path, cache=False)
    assert ds.version == "v1.0-trainval"
    idx = ds.index
    assert len(idx.sd_timestamp) == 2 * (400 + 6 * 40)  # all LiDAR rows + camera keyframes; radars dropped
    for s in ds.scenes:
        tokens = ds.sample_tokens(s.name)
        assert len(tokens) == 40
        rows = ds._keyframe_rows(tokens[-1])[2]
        assert (rows >= 0).all()  # six cameras and LIDAR_TOP
        chain = ds._sweep_rows(int(rows[-1]), 50)
        assert len(chain) == 50 and all(idx.sd_timestamp[a] > idx.sd_timestamp[b] for a, b in zip(chain, chain[1:]))
        assert "sweeps/LIDAR_TOP/" in idx.sd_filename[chain[0]]

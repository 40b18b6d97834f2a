"""The default Rerun layout, built in one place."""

from __future__ import annotations

import rerun.blueprint as rrb

CAMERA = "world/ego/cam_front"


def _view3d(name: str, contents: list[str]) -> rrb.Spatial3DView:
    # Origin at the ego: the views follow the car, and every 3D view starts from the same eye.
    return rrb.Spatial3DView(name=name, origin="world/ego", contents=contents)


def default_blueprint(with_model: bool, n_levels: int = 0, timeline: str | None = None) -> rrb.Blueprint:
    """Camera with projected LiDAR on top; below, 3D views (prediction | ground truth | errors with a
    model, LiDAR | ground truth without), IoU over time, and the decoder levels in a tab.
    ``timeline``: the one the time panel starts on (e.g. "rank" for a ranked failure recording)."""
    camera = rrb.Spatial2DView(
        name="CAM_FRONT", origin=CAMERA, contents=[f"{CAMERA}/image", f"{CAMERA}/lidar", f"{CAMERA}/overlay/**"]
    )
    sensors = ["world/ego/lidar", "world/ego/cam_front"]
    if not with_model:
        main = rrb.Horizontal(
            _view3d("LiDAR", ["world/ego/lidar", f"{CAMERA}"]),
            _view3d("Ground truth", ["world/ego/occ/gt", f"{CAMERA}"]),
        )
        return rrb.Blueprint(rrb.Vertical(camera, main, row_shares=[1, 1]), rrb.TimePanel(state="expanded", timeline=timeline), collapse_panels=False)

    views3d = rrb.Horizontal(
        _view3d("Prediction", ["world/ego/occ/pred", *sensors[1:]]),
        _view3d("Ground truth", ["world/ego/occ/gt", *sensors[1:]]),
        _view3d("Errors", ["world/ego/occ/errors/**", *sensors[1:]]),
    )
    levels = [
        _view3d(f"Level {k}", [f"world/ego/occ/levels/{k}/kept", f"world/ego/occ/levels/{k}/pruned"]) for k in range(n_levels)
    ]
    inputs = _view3d("Fused input", ["world/ego/occ/input", "world/ego/lidar", *sensors[1:]])
    tabs = rrb.Tabs(views3d, inputs, *levels, name="3D")
    side = rrb.Vertical(
        rrb.TimeSeriesView(name="IoU", origin="metrics", contents=["metrics/iou", "metrics/miou", "metrics/precision", "metrics/recall"]),
        rrb.Horizontal(rrb.Spatial2DView(name="BEV prediction", origin="bev/pred"), rrb.Spatial2DView(name="BEV ground truth", origin="bev/gt")),
        rrb.TextDocumentView(name="Summary", origin="summary"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(camera, tabs, row_shares=[2, 3]), side, column_shares=[3, 1]),
        rrb.TimePanel(state="expanded", timeline=timeline),
        collapse_panels=False,
    )

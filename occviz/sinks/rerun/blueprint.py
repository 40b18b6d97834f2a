"""The default Rerun layout, built in one place."""

from __future__ import annotations

import rerun.blueprint as rrb

from occviz.layers import names as n
from occviz.layers.names import camera_path

CAMERA = camera_path("CAM_FRONT")
# The six cameras as rerun's nuScenes example lays them out: the front three over the back three,
# left to right (front-left, front, front-right over back-left, back, back-right).
GRID = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
GRID_COLUMNS = 3
CAMERA_PATHS = [camera_path(ch) for ch in GRID]


# Every 3D view starts from this eye (ego frame: x forward, z up): high above and behind the car, looking
# down at the ego, so the whole 80 x 80 m grid the six cameras cover is in view and prediction, ground
# truth and errors line up side by side.
EYE = rrb.EyeControls3D(position=[-30.0, 12.0, 42.0], look_target=[4.0, 0.0, 0.0], eye_up=[0.0, 0.0, 1.0])


def _view3d(name: str, contents: list[str]) -> rrb.Spatial3DView:
    # Origin at the ego: the views follow the car.
    return rrb.Spatial3DView(name=name, origin=n.EGO, contents=contents, eye_controls=EYE)


def _cameras(name: str, layers: list[str], suffix: str = "") -> rrb.Grid:
    """The six cameras in a 2x3 grid (``GRID``), each view showing ``layers`` of its camera."""
    views = [rrb.Spatial2DView(name=f"{ch}{suffix}", origin=camera_path(ch), contents=[n.camera_entity(ch, layer) for layer in layers])
             for ch in GRID]
    return rrb.Grid(*views, grid_columns=GRID_COLUMNS, name=name)


def default_blueprint(with_model: bool, n_levels: int = 0, timeline: str | None = None, has_input: bool = True,
                      compare: str | None = None, audit: bool = False) -> rrb.Blueprint:
    """The six cameras with projected LiDAR on top (a 2x3 grid; tabs: the same grid with the prediction
    and the errors drawn over each image); below, 3D views (prediction | ground truth | errors with a
    model, LiDAR | ground truth without), IoU over time, and the decoder levels in a tab.
    ``timeline``: the one the time panel starts on (e.g. "rank" for a ranked failure recording).
    ``has_input``: the source has a fused input (a prediction folder has not); ``compare``: the second
    source's layer key (its layers under models/<key>/), adding a comparison tab; ``audit``: a view of the
    label audit's flagged voxels over the ground truth."""
    timeline = timeline or "frame"
    camera = _cameras("Cameras + LiDAR", [n.IMAGE, n.LIDAR_POINTS, n.BOXES])
    # the frustums (the camera entities alone, not their images) in every 3D view, and the 3D boxes
    sensors = [n.LIDAR, *CAMERA_PATHS, n.BOXES_PATH, n.BOX_VELOCITY_PATH]
    audited = [_view3d("Audit", [f"{n.EGO}/{n.AUDIT_ROOT}/**", n.LIDAR, *sensors[1:]])] if audit else []
    if not with_model:
        main = rrb.Horizontal(
            _view3d("LiDAR", sensors),
            _view3d("Ground truth", [n.voxel_path(n.GT), n.points_path(n.FLOW_GT), *sensors[1:]]),
            *audited,
        )
        return rrb.Blueprint(rrb.Vertical(camera, main, row_shares=[1, 1]), rrb.TimePanel(state="expanded", timeline=timeline), collapse_panels=False)

    views3d = rrb.Horizontal(
        _view3d("Prediction", [n.voxel_path(n.PRED), *sensors[1:]]),
        _view3d("Ground truth", [n.voxel_path(n.GT), *sensors[1:]]),
        _view3d("Errors", [n.voxel_path(n.error(e)) for e in n.ERROR_SETS] + sensors[1:]),
    )
    # motion: the ground truth's and the prediction's flow arrows, and the flow error on the true positives
    flow = rrb.Horizontal(
        _view3d("Flow: ground truth", [n.points_path(n.FLOW_GT), *sensors[1:]]),
        _view3d("Flow: prediction", [n.points_path(n.FLOW_PRED), *sensors[1:]]),
        _view3d("Flow error", [n.voxel_path(n.FLOW_ERROR), *sensors[1:]]),
        name="Flow",
    )
    # the false negatives again, split by the decoder stage that lost them (occviz.layers.attribution);
    # only a model with decoder levels has them
    fn = n.voxel_path(n.error("fn"))
    why = [_view3d("Why missed", [f"{fn}/**", f"- {fn}", n.voxel_path(n.error("wrong_class")), *sensors[1:]])] if n_levels else []
    levels = [
        _view3d(f"Level {k}", [n.voxel_path(n.level(k, "kept")), n.voxel_path(n.level(k, "pruned"))]) for k in range(n_levels)
    ]
    overlays = [_cameras("Prediction on images", [n.overlay("pred")], " prediction"), _cameras("Errors on images", [n.overlay("errors")], " errors")]
    cameras = rrb.Tabs(camera, *overlays, name="Camera")
    inputs = [_view3d("Fused input", [n.voxel_path(n.INPUT), n.LIDAR, *sensors[1:]])] if has_input else []
    series = [n.metric(m) for m in n.METRICS]
    compared = []
    if compare is not None:
        compared = [rrb.Horizontal(
            _view3d("Comparison", [n.voxel_path(n.compare("**")), *sensors[1:]]),
            _view3d(f"Prediction {compare}", [n.voxel_path(n.prefixed(n.PRED, compare)), *sensors[1:]]),
            _view3d(f"Errors {compare}", [n.voxel_path(n.prefixed(n.error(e), compare)) for e in n.ERROR_SETS] + sensors[1:]),
            name="Compare",
        )]
        series += [n.prefixed(n.metric("iou"), compare), n.prefixed(n.metric("miou"), compare)]
        cameras = rrb.Tabs(camera, *overlays, _cameras(f"Errors {compare} on images", [n.prefixed(n.overlay("errors"), compare)], f" errors {compare}"),
                           name="Camera")
    tabs = rrb.Tabs(views3d, *why, flow, *compared, *inputs, *levels, *audited, name="3D")
    side = rrb.Vertical(
        rrb.Tabs(
            rrb.TimeSeriesView(name="IoU", origin=n.METRICS_ROOT, contents=series),
            rrb.TimeSeriesView(name="Level recall", origin=n.metric("levels")),
        ),
        rrb.Horizontal(rrb.Spatial2DView(name="BEV prediction", origin=n.bev("pred")), rrb.Spatial2DView(name="BEV ground truth", origin=n.bev("gt")),
                       rrb.Spatial2DView(name="BEV flow", origin=n.bev("flow"))),
        rrb.TextDocumentView(name="Summary", origin=n.SUMMARY),
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(cameras, tabs, row_shares=[1, 1]), side, column_shares=[3, 1]),
        rrb.TimePanel(state="expanded", timeline=timeline),
        collapse_panels=False,
    )

"""A dataset's scenes as the viewer lists them (the dataset itself: ``occmodel.data.dataroot.open_dataset``)."""

from __future__ import annotations

from occmodel.data.nuscenes import NuScenes


def scene_listing(ds: NuScenes, split: str | None = None):
    """The scenes as a listing (``occviz list``): token, name, split, keyframes, ground truth present."""
    from occmodel.data.keyframes import scene_items, scene_splits
    from occmodel.runtime.console import Column, Listing, count

    splits = scene_splits(ds)
    if split is not None and not splits:
        from occmodel.runtime.errors import DataError

        raise DataError(f"--split {split}: {ds.shown_root} names no splits (no annotations.json beside gts/)")
    rows = []
    for s in ds.scenes:
        if split is not None and splits.get(s.name) != split:
            continue
        items = scene_items(ds, s.token)
        rows.append({"token": s.token, "name": s.name, "split": splits.get(s.name), "keyframes": s.nbr_samples,
                     "gt": sum(ds.has_gt(it.sample_token) for it in items), "description": s.description})
    cols = [Column("token"), Column("name"), Column("split", fmt=lambda v: v or "-"), Column("keyframes", right=True),
            Column("gt", "GT", fmt=str, right=True), Column("description")]
    title = f"{ds.shown_root} ({ds.version})" + (f", {split} split: {count(len(rows), 'scene')}" if split else "")
    return Listing(title, cols, rows)

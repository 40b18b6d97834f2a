"""A dataset's scenes as the viewer lists them (the dataset itself: ``occmodel.data.dataroot.open_dataset``)."""

from __future__ import annotations

from occmodel.data.nuscenes import NuScenes


def scene_splits(ds: NuScenes) -> dict[str, str]:
    """Scene name -> its split (train / val); empty when the dataset names no splits."""
    from occmodel.runtime.errors import DataError

    try:
        return {name: split for split in ("train", "val") for name in ds.split_scenes(split)}
    except DataError:  # no annotations.json and not v1.0-mini: the scenes have no split
        return {}


def scene_listing(ds: NuScenes, split: str | None = None):
    """The scenes as a listing (``occviz list``): token, name, split, keyframes, ground truth present."""
    from occmodel.runtime.console import Column, Listing, count

    splits = scene_splits(ds)
    if split is not None and not splits:
        from occmodel.runtime.errors import DataError

        raise DataError(f"--split {split}: {ds.shown_root} names no splits (no annotations.json beside gts/)")
    rows = []
    for s in ds.scenes:
        if split is not None and splits.get(s.name) != split:
            continue
        tokens = ds.sample_tokens(s.token)
        rows.append({"token": s.token, "name": s.name, "split": splits.get(s.name), "keyframes": s.nbr_samples,
                     "gt": sum(ds.has_gt(t) for t in tokens), "description": s.description})
    cols = [Column("token"), Column("name"), Column("split", fmt=lambda v: v or "-"), Column("keyframes", right=True),
            Column("gt", "GT", fmt=str, right=True), Column("description")]
    title = f"{ds.shown_root} ({ds.version})" + (f", {split} split: {count(len(rows), 'scene')}" if split else "")
    return Listing(title, cols, rows)

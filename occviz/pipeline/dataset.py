"""Where frames come from: the user's nuScenes + Occ3D folders, or the embedded synthetic dataset."""

from __future__ import annotations

from pathlib import Path

from occmodel.data.nuscenes import NuScenes


def open_dataset(dataroot: str | Path | None = None, version: str | None = None, occ_root: str | Path | None = None,
                 scene: str | None | bool = False) -> NuScenes:
    """Open a dataroot, or the embedded dataset (generated into the user cache on first use).

    ``scene`` (a token/name, or None for the first scene): only that embedded scene is needed now
    (``occviz scene``); on first use it is generated first and the rest of the set in the
    background (occmodel.data.cache). False (the default): the whole embedded set."""
    if dataroot is None:
        from occmodel.data.cache import embedded_dataroot, embedded_for_scene

        root = embedded_for_scene(scene, progress=True) if scene is not False else embedded_dataroot(progress=True)
        ds = NuScenes(root, version=version, occ_root=occ_root)
        ds.shown_root = "<embedded dataset>"  # errors name what the user chose, not a cache path
        return ds
    return NuScenes(dataroot, version=version, occ_root=occ_root)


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

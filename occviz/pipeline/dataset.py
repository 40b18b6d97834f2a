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

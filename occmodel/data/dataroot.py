"""The dataset a command line names: a nuScenes root, its version folder and where its ground truth lives
(``--dataroot``, ``--version``, ``--occ-root``), or the embedded synthetic set. Both command lines open
their datasets here."""

from __future__ import annotations

from pathlib import Path

from occmodel.data.nuscenes import NuScenes

EMBEDDED = "<embedded dataset>"  # how errors name the embedded set: what the user chose, not a cache path


def open_dataset(dataroot: str | Path | None = None, version: str | None = None, occ_root: str | Path | None = None,
                 scene: str | None | bool = False, labels=None) -> NuScenes:
    """Open a dataroot, or the embedded dataset (generated into the user cache on first use).

    ``scene`` (a token/name, or None for the first scene): only that embedded scene is needed now
    (``occviz scene``); on first use it is generated first and the rest of the set in the
    background (occmodel.data.cache). False (the default): the whole embedded set. ``labels``: the
    label set to read (``occmodel.data.labelsets``; default: the one the ground-truth folder holds)."""
    if dataroot is not None:
        return NuScenes(dataroot, version=version, occ_root=occ_root, labels=labels)
    from occmodel.data.cache import embedded_dataroot, embedded_for_scene

    root = embedded_for_scene(scene, progress=True) if scene is not False else embedded_dataroot(progress=True)
    ds = NuScenes(root, version=version, occ_root=occ_root, labels=labels)
    ds.shown_root = EMBEDDED
    return ds


def as_dataset(data: str | Path | NuScenes) -> NuScenes:
    """A dataset as given, or the one at a dataroot path (the library's callers pass either)."""
    return data if isinstance(data, NuScenes) else NuScenes(data)


def reopen(ds: NuScenes, labels=None) -> NuScenes:
    """``ds`` read with another label set (same root, version and ground-truth folder); ``ds`` itself
    when ``labels`` is None or the set it reads already."""
    if labels is None or labels == ds.occ.labels.key:
        return ds
    out = NuScenes(ds.dataroot, ds.version, occ_root=ds.occ.root, labels=labels)
    out.shown_root = ds.shown_root
    return out

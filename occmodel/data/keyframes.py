"""Which keyframes there are: of a scene, of a split, of the whole dataset, in the one order every
consumer walks them (scene by scene as the split lists them, each scene in time order).

The readers answer ``split_scenes`` and ``sample_tokens``; everything else asks here, so the frame
pipeline, the ground-truth ray cache, training and the viewer agree on a split's keyframes. The frame
pipeline (``occmodel.pipeline.frames``) turns these items into frames.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Item:
    """A keyframe to process: its sample token, its index in its scene, and its rank (ranked lists)."""

    sample_token: str
    index: int
    rank: int | None = None


def scene_items(ds, scene: str, start: int = 0, stop: int | None = None) -> list[Item]:
    """Keyframes ``start``..``stop`` (exclusive) of ``scene`` (name or token)."""
    tokens = ds.sample_tokens(scene)
    stop = len(tokens) if stop is None else min(stop, len(tokens))
    return [Item(tokens[i], i) for i in range(start, stop)]


def split_scene_items(ds, split: str) -> dict[str, list[Item]]:
    """Scene name -> its keyframes, for every scene of ``split`` in the split's order."""
    return {scene: scene_items(ds, scene) for scene in ds.split_scenes(split)}


def split_items(ds, split: str, limit: int | None = None) -> list[Item]:
    """Every keyframe of ``split``, scene by scene (at most ``limit``)."""
    items = [it for scene in split_scene_items(ds, split).values() for it in scene]
    return items[:limit] if limit else items


def split_tokens(ds, split: str, limit: int | None = None, with_gt: bool = False) -> list[str]:
    """The sample tokens of ``split_items`` (``with_gt``: only the keyframes that have ground truth)."""
    return [it.sample_token for it in split_items(ds, split, limit) if not with_gt or ds.has_gt(it.sample_token)]


def dataset_items(ds) -> list[tuple[str, Item]]:
    """Every keyframe of every scene of ``ds``, scene by scene: (scene name, item) pairs."""
    return [(rec.name, it) for rec in ds.scenes for it in scene_items(ds, rec.token)]


def dataset_tokens(ds) -> set[str]:
    """Every keyframe's sample token, of every scene the dataset has."""
    return {it.sample_token for s in ds.scenes for it in scene_items(ds, s.token)}


def scene_splits(ds) -> dict[str, str]:
    """Scene name -> its split (train / val); empty when the dataset names no splits."""
    from occmodel.runtime.errors import DataError

    try:
        return {name: split for split in ("train", "val") for name in ds.split_scenes(split)}
    except DataError:  # no annotations.json and not v1.0-mini: the scenes have no split
        return {}


def split_scene_names(ds, split: str | None) -> set[str] | None:
    """The names of ``split``'s scenes (None for no split: every scene)."""
    if split is None:
        return None
    return {name for name, sp in scene_splits(ds).items() if sp == split}

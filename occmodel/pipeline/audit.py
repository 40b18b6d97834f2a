"""A split or scene's ground truth audited against the sensors (``occmodel.eval.audit``): keyframes read
through the frame pipeline, each scene audited once its keyframes are in, and the results ranked, tabled
and written as JSON.

A scene's keyframes are held (labels, static returns, boxes; no images) until its last one is read, since
``unsupported`` and ``trail`` look at the whole scene; keyframes come scene by scene.
"""

from __future__ import annotations

from typing import Callable, Iterator, Sequence

from occmodel.eval import audit as A
from occmodel.pipeline.frames import Item, frame_results
from occmodel.runtime.console import Column, Listing
from occmodel.runtime.errors import DataError


def parse_checks(names: Sequence[str] | None) -> tuple[str, ...]:
    """--check names (default: every check) in the audit's order; an unknown one is one line."""
    if not names:
        return A.CHECKS
    for n in names:
        if n not in A.CHECKS:
            raise DataError(A.unknown_check(n))
    return tuple(c for c in A.CHECKS if c in names)


def audit_items(ds, items: Sequence[Item], checks: Sequence[str] = A.CHECKS, sweeps: int = A.SWEEPS,
                on_frame: Callable[[int, int], None] | None = None) -> Iterator[A.KeyframeAudit]:
    """The audits of ``items`` (whole scenes, in scene order), scene by scene. Keyframes without ground
    truth have nothing to audit and are passed over."""
    scene: list[A.Keyframe] = []
    for res in frame_results(ds, list(items), scoring=None, with_image=False, coverage=None, on_frame=on_frame):
        f = res.frame
        if scene and f.scene_name != scene[0].scene_name:
            yield from A.audit_scene(scene, checks)
            scene = []
        if f.gt is not None:
            scene.append(A.keyframe(f, sweeps))
    if scene:
        yield from A.audit_scene(scene, checks)


def check_by(by: str | None, checks: Sequence[str]) -> str | None:
    """--by: one of the checks run (None: their total)."""
    if by is not None and by not in checks:
        raise DataError(f"--by {by}: rank by one of the checks run ({', '.join(checks)})")
    return by


def _score(a: A.KeyframeAudit, by: str | None) -> int:
    if by is None:
        return a.total()
    r = a.results.get(by)
    return -1 if r is None else r.count  # not available: after every keyframe that has the check


def ranked(audits: list[A.KeyframeAudit], by: str | None = None) -> list[A.KeyframeAudit]:
    """Worst first: most flagged voxels over the checks (``by``: of that check), then scene order."""
    return sorted(audits, key=lambda a: -_score(a, by))


def _count(r) -> int | None:
    return None if r is None else r.count


def listing(audits: list[A.KeyframeAudit], checks: Sequence[str], top: int, what: str, by: str | None = None) -> Listing:
    """The ``top`` worst keyframes: rank, scene, frame, sample token, each check's count ('-': not available)."""
    rows = []
    for rank, a in enumerate(ranked(audits, by)[:top], 1):
        row = {"rank": rank, "scene": a.scene_name, "frame": a.index, "sample_token": a.sample_token}
        row.update({c: _count(a.results.get(c)) for c in checks})
        row["total"] = a.total()
        rows.append(row)
    fmt = lambda v: "-" if v is None else str(v)  # noqa: E731
    cols = [Column("rank", right=True), Column("scene"), Column("frame", right=True), Column("sample_token", "sample token")]
    cols += [Column(c, fmt=fmt, right=True) for c in checks] + [Column("total", right=True)]
    order = "flagged voxels" if by is None else f"by {by}"
    return Listing(f"Label audit: {what}, worst {len(rows)} of {len(audits)} keyframes ({order})", cols, rows,
                   caption=caption(audits, checks))


def totals(audits: list[A.KeyframeAudit], checks: Sequence[str]) -> dict:
    """check -> flagged voxels over every keyframe that has the check (None: available on none)."""
    out = {}
    for c in checks:
        got = [a.results[c].count for a in audits if a.results.get(c) is not None]
        out[c] = sum(got) if got else None
    return out


def caption(audits: list[A.KeyframeAudit], checks: Sequence[str]) -> str:
    parts = [f"{c} {A.NOT_AVAILABLE if n is None else n}" for c, n in totals(audits, checks).items()]
    return "over all keyframes: " + ", ".join(parts)


def keyframe_json(a: A.KeyframeAudit, checks: Sequence[str]) -> dict:
    """One keyframe's entry: each check's count and flagged voxels ([x, y, z] indices on the 200x200x16 grid); a
    check without annotations to work on is ``null`` with a note."""
    entry = {"sample_token": a.sample_token, "scene": a.scene_name, "frame": a.index, "total": a.total(),
             "counts": {c: _count(a.results.get(c)) for c in checks}, "voxels": {}, "not_available": {}}
    for c in checks:
        r = a.results.get(c)
        if r is None:
            entry["not_available"][c] = A.NOT_AVAILABLE
            entry["voxels"][c] = None
        else:
            entry["voxels"][c] = r.voxels.tolist()
            if r.detail:
                entry.setdefault("detail", {})[c] = dict(r.detail)
    return entry


def audit_json_chunks(audits: list[A.KeyframeAudit], checks: Sequence[str], what: str, by: str | None = None) -> Iterator[str]:
    """The JSON document, a keyframe at a time (worst first, as ``ranked``): the head (what, checks, ranking,
    thresholds, totals), then ``keyframes``. One keyframe's voxel lists are Python objects at a time, not a
    split's (a voxel is 12 bytes in the audit's arrays and ten times that as a list of ints)."""
    import json

    head = {"what": what, "checks": list(checks), "ranked_by": by or "total", "thresholds": dict(A.THRESHOLDS),
            "keyframes_audited": len(audits), "totals": totals(audits, checks)}
    yield json.dumps(head)[:-1] + ', "keyframes": ['
    for k, a in enumerate(ranked(audits, by)):
        yield ("" if k == 0 else ", ") + json.dumps(keyframe_json(a, checks))
    yield "]}\n"

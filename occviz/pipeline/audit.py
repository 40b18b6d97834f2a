"""``occviz audit``: a split or scene audited (``occmodel.pipeline.audit``) under a progress bar on stderr,
the worst keyframes as a table, everything as JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from occmodel.pipeline import audit as audit_pipeline
from occmodel.pipeline.frames import scene_items, split_items
from occmodel.runtime.errors import DataError
from occviz.pipeline.ranking import _progress


def audit_targets(ds, split: str, scene: str | None) -> tuple[list, str]:
    """The keyframes to audit and how to name them: one scene's, or a split's."""
    if scene is not None:
        rec = ds.scene(scene)
        return scene_items(ds, rec.token), rec.name
    items = split_items(ds, split)
    if not items:
        raise DataError(f"{ds.shown_root}: the {split} split has no keyframes; choose --split train or val, or --scene")
    return items, f"the {split} split"


def check_label_set(ds) -> None:
    """The audit reads Occ3D's labels and masks; another label set (OpenOcc v2: no masks, other ids) is one line."""
    labels = getattr(ds.occ, "labels", None)
    if labels is not None and labels.key != "occ3d":
        raise DataError(f"{ds.shown_root}: holds {labels.title} ground truth; the label audit checks Occ3D's labels and "
                        "visibility masks (gts/): audit a dataroot with Occ3D ground truth")


def audits_of(ds, items: list, checks: Sequence[str], label: str, progress: bool = True, voxels: bool = True) -> list:
    """Every keyframe of ``items`` audited, under a progress bar (stderr); without ``voxels`` only the counts
    are kept."""
    with _progress("audit", progress) as bar:
        task = bar.add_task(label, total=len(items))
        got = audit_pipeline.audit_items(ds, items, checks, on_frame=lambda i, n: bar.update(task, completed=i))
        return [a if voxels else a.counts_only() for a in got]


def write_audit_json(chunks, target: Path) -> None:
    """The JSON's chunks to ``target``: '-' is stdout, anything else a file written atomically."""
    import sys

    from occmodel.runtime.atomic import write_with

    if str(target) == "-":
        for c in chunks:
            sys.stdout.write(c)
        sys.stdout.flush()
        return

    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            for c in chunks:
                f.write(c)

    write_with(target, write)


def run_audit(ds, checks: Sequence[str], *, split: str, scene: str | None, top: int, json_out: Path | None, out, err,
              by: str | None = None) -> list:
    """The command: audit, print the worst ``top`` keyframes (unless the JSON goes to stdout), write the JSON."""
    from occmodel.runtime.console import print_table

    check_label_set(ds)
    items, what = audit_targets(ds, split, scene)
    audits = audits_of(ds, items, checks, what, voxels=json_out is not None)
    if not audits:
        raise DataError(f"{ds.shown_root}: no keyframe of {what} has ground truth; nothing to audit")
    to_stdout = json_out is not None and str(json_out) == "-"
    if not to_stdout:
        print_table(out, audit_pipeline.listing(audits, checks, top, what, by).table())
    if json_out is not None:
        write_audit_json(audit_pipeline.audit_json_chunks(audits, checks, what, by), json_out)
        if not to_stdout:
            out.print(f"wrote the audit of {len(audits)} keyframes to {json_out}", soft_wrap=True, highlight=False, markup=False)
    return audits


def scene_audits(ds, scene_tokens: Sequence[str], checks: Sequence[str], progress: bool = True) -> dict:
    """sample token -> KeyframeAudit for every keyframe of the scenes (each audited whole: its checks look at
    all its keyframes, whichever of them are shown)."""
    check_label_set(ds)
    items = [it for token in scene_tokens for it in scene_items(ds, token)]
    return {a.sample_token: a for a in audits_of(ds, items, checks, "scenes to show", progress)}


def audit_wrap(audits: dict, inner=None):
    """A ``wrap`` for ``occviz.pipeline.run.record``: the audit's layers added to each frame, then ``inner``
    (a session's filter) in front (so a session's layer list does not hide the audit it asks for)."""
    from occviz.sinks.audited import AuditedSink

    def wrap(sink):
        audited = AuditedSink(sink, audits)
        return inner(audited) if inner is not None else audited

    return wrap


def audit_options(ds, scene_tokens: Sequence[str], checks: Sequence[str], inner=None) -> dict:
    """``record``'s options for recording ``scene_tokens`` with their audit: ``wrap`` and ``audit``."""
    return {"wrap": audit_wrap(scene_audits(ds, scene_tokens, checks), inner), "audit": True}

"""The label audit's flagged voxels (``occmodel.eval.audit``) as voxel layers ``audit/<check>``, one colour
per check."""

from __future__ import annotations

import numpy as np

from occmodel import geometry
from occviz.layers import names

# None is near a class colour or an error colour (CIEDE2000 >= 20 from every one); they stay apart from one another
# (>= 14 for normal, protan, deutan and tritan readers under Machado et al.'s simulation).
AUDIT_COLORS = {
    "missing": np.array([180, 120, 0], np.uint8),  # ochre
    "unsupported": np.array([0, 120, 120], np.uint8),  # teal
    "outside_box": np.array([20, 60, 180], np.uint8),  # blue
    "trail": np.array([180, 160, 140], np.uint8),  # beige
    "unobserved": np.array([0, 40, 80], np.uint8),  # navy
    "mask_camera": np.array([60, 0, 0], np.uint8),  # maroon
}


def audit_voxels(audit) -> dict:
    """``occmodel.eval.audit.KeyframeAudit`` -> {``audit/<check>``: Voxels} for each check it ran that is
    available (a box check without annotations has no layer: nothing was looked at)."""
    from occviz.layers.frame import Voxels

    out = {}
    for check, flagged in audit.results.items():
        if flagged is None:
            continue
        ijk = np.asarray(flagged.voxels, np.int32).reshape(-1, 3)
        out[names.audit(check)] = Voxels(ijk, (geometry.VOXEL_SIZE,) * 3, np.broadcast_to(AUDIT_COLORS[check], (len(ijk), 3)).copy())
    return out


def add_audit_layers(layers, audits: dict) -> None:
    """The audit of ``layers``' keyframe (``audits``: sample token -> KeyframeAudit) added to its voxels."""
    audit = audits.get(layers.sample_token)
    if audit is not None:
        layers.voxels.update(audit_voxels(audit))

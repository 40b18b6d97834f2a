"""Which voxels a score counts: the evaluation regions, their default and how the commands describe them.

Kept free of imports so the command lines can show their help without loading numpy or torch.

- ``all``: Occ3D's protocol, ``mask_camera`` over the whole 200x200x16 grid (the default everywhere:
  ``occmodel eval``, the viewer's metrics, ``occviz worst``, sessions).
- ``front``: ``mask_camera`` within CAM_FRONT's view, the setting of Sze & Kunze's front-camera model.
"""

REGIONS = ("all", "front")
DEFAULT_REGION = "all"
REGION_HELP = ("voxels scored: all (Occ3D's protocol: mask_camera over the whole grid; the default) | "
               "front (mask_camera within CAM_FRONT: the paper's front-camera setting)")


def region_error(region: str) -> str:
    """The one line a wrong region gets: what was given and what the choices mean."""
    return (f"unknown region {region!r}; use --region all (Occ3D's mask_camera over the whole grid, the default) "
            "or --region front (mask_camera within CAM_FRONT, the paper's setting)")

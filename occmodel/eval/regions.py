"""Which voxels a score counts: the evaluation regions (``occmodel.runtime.choices.Region``) and their default.

- ``all``: Occ3D's protocol, ``mask_camera`` over the whole 200x200x16 grid (the default everywhere:
  ``occmodel eval``, the viewer's metrics, ``occviz worst``, sessions).
- ``front``: ``mask_camera`` within CAM_FRONT's view, the setting of Sze & Kunze's front-camera model.
"""

from occmodel.runtime.choices import Region

REGIONS = Region.values()
DEFAULT_REGION = Region.all.value


def region_error(region: str) -> str:
    """The one line a wrong region gets: what was given and what the choices mean."""
    return (f"unknown region {region!r}; use --region all (Occ3D's mask_camera over the whole grid, the default) "
            "or --region front (mask_camera within CAM_FRONT, the paper's setting)")

"""The embedded dataset: a default synthetic dataset generated on first use and kept in a cache.

Folder: ``$OCCVIZ_DATA_DIR`` if set, else ``$XDG_CACHE_HOME/occviz/synth-v<N>`` (``~/.cache`` when
XDG_CACHE_HOME is unset), N being the generator version, so a cache written by an incompatible
generator is never reused. Generation goes to a temporary sibling folder that is renamed into
place only when complete: an interrupted run never leaves a half dataset behind.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from occmodel.data.errors import OutputExistsError
from occmodel.data.synth import GENERATOR_VERSION, generate

DEFAULT_SCENES = 10
DEFAULT_FRAMES = 20
DEFAULT_SEED = 0
_MARKER = "annotations.json"  # written last by the generator


def default_dataroot() -> Path:
    """Where the embedded dataset lives (whether or not it exists yet)."""
    env = os.environ.get("OCCVIZ_DATA_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "occviz" / f"synth-v{GENERATOR_VERSION}"


def is_complete(root: Path) -> bool:
    return (root / _MARKER).is_file() and (root / "v1.0-mini" / "sample_data.json").is_file()


def embedded_dataroot(progress: bool = True) -> Path:
    """The embedded dataset folder, generating it (10 scenes x 20 keyframes, seed 0) on first use."""
    root = default_dataroot()
    if is_complete(root):
        return root
    if root.exists() and any(root.iterdir()):
        raise OutputExistsError(
            f"{root} exists but does not hold a complete synthetic dataset; delete it (or point "
            "OCCVIZ_DATA_DIR elsewhere) to have it regenerated"
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    try:
        generate(tmp, scenes=DEFAULT_SCENES, frames=DEFAULT_FRAMES, seed=DEFAULT_SEED, progress=progress)
        if root.exists():
            root.rmdir()  # an empty folder (checked above) is in the way of the rename
        try:
            os.replace(tmp, root)
        except OSError:
            if is_complete(root):  # another process finished first: use theirs
                shutil.rmtree(tmp, ignore_errors=True)
                return root
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root

"""Directories of occupancy predictions: detect, read, validate and write the two layouts people use.

- ``occ3d`` (the Occ3D / CVPR2023 challenge submission): ``<dir>/<sample_token>.npz`` holding
  ``semantics``, uint8 (200,200,16); SparseOcc's key ``pred``, the key ``arr_0`` (``np.savez(path,
  labels)``) or any single array is accepted too.
- ``per-scene`` (what FlashOcc / BEVDet-style tools save, mirroring Occ3D's ``gts/``):
  ``<dir>/<scene_name>/<sample_token>/labels.npz`` holding ``semantics`` (or ``pred``; other keys ignored).

Either file may also hold ``flow``, float (200,200,16,2): each voxel's predicted velocity in m/s along
ego x and y, scored by mAVE where the label set has flow (OpenOcc v2).

The volume is indexed [x, y, z] on the grid of the label set it is scored in, with that set's class
ids (Occ3D-nuScenes: 0..17, 17 = free; OpenOcc v2: 0..16, 16 = free), exactly as the ground truth.
Names found in a directory are tokens, never paths: only plain names are indexed.
"""

from __future__ import annotations

import os
import re
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occmodel.data.labelsets import OCC3D, LabelSet
from occmodel.data.openocc import check_flow, check_semantics
from occmodel.runtime.choices import Layout
from occmodel.runtime.errors import DataError

LAYOUT_HELP = ("the Occ3D challenge layout <dir>/<sample_token>.npz, or the per-scene layout "
               "<dir>/<scene_name>/<sample_token>/labels.npz")
# nuScenes tokens are 32 hex digits and scene names like scene-0061; anything with a separator,
# a dot-dot or odd characters is not a name we will turn into a path.
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def safe_name(name: str, what: str) -> str:
    """``name`` if it is a plain file name (no separators, not '.' / '..'); else a DataError."""
    if not _NAME.match(name) or name in (".", "..") or ".." in name:
        raise DataError(f"{what} {name!r} cannot be used as a file name (expected letters, digits, '-', '_', '.')")
    return name


def _check_layout(shape: tuple, dtype: np.dtype, shown: str, labels: LabelSet = OCC3D) -> None:
    if tuple(shape) != labels.grid_shape:
        raise DataError(f"{shown}: prediction has shape {tuple(shape)}, expected {labels.grid_shape} (the {labels.title} grid)")
    if dtype.kind not in "ui":
        raise DataError(f"{shown}: prediction has dtype {dtype}, expected integer class ids (uint8)")


def check_labels(arr: np.ndarray, shown: str, labels: LabelSet = OCC3D) -> np.ndarray:
    """A prediction volume -> uint8 (200,200,16) class ids, or one-line DataError naming ``shown``."""
    return check_semantics(arr, shown, labels, "prediction")


def labels_key(keys: list[str], shown: str) -> str:
    """Which array of an .npz holds the labels: ``semantics``, else ``pred`` (what SparseOcc's test script
    saves), else ``arr_0`` (``np.savez(path, labels)``) or the only array other than ``flow``."""
    for key in ("semantics", "pred", "arr_0"):
        if key in keys:
            return key
    rest = [k for k in keys if k != "flow"]
    if len(rest) == 1:
        return rest[0]
    raise DataError(f"{shown}: no 'semantics' (or 'pred', 'arr_0') array (has {', '.join(keys) or 'nothing'}); "
                    "save the prediction as semantics=<uint8 (200,200,16)>")


_UNREADABLE = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)


def _unreadable(e: Exception, shown: str) -> DataError:
    """The one line for a prediction file that cannot be read."""
    if isinstance(e, FileNotFoundError):
        return DataError(f"{shown}: prediction file not found")
    return DataError(f"{shown}: not a readable .npz prediction ({e})")


def read_prediction_file(path: str | Path, shown: str | None = None, labels: LabelSet = OCC3D) -> tuple[np.ndarray, np.ndarray | None]:
    """One prediction file -> (labels, flow (200,200,16,2) float32 or None where it holds no ``flow``)."""
    path = Path(path)
    shown = shown or str(path)
    flow = None
    try:
        with np.load(path, allow_pickle=False) as z:
            if isinstance(z, np.ndarray):  # a .npy is the array
                arr = z
            else:
                arr = z[labels_key(list(z.files), shown)]
                if "flow" in z.files:
                    flow = z["flow"]
    except _UNREADABLE as e:
        raise _unreadable(e, shown) from None
    return check_labels(arr, shown, labels), (None if flow is None else check_flow(flow, shown))


def check_header(path: str | Path, shown: str | None = None, labels: LabelSet = OCC3D) -> None:
    """An .npz prediction's labels array has the right key, shape and dtype, read from the archive's index
    and the array's header alone (no array is decompressed): a truncated or wrong file is found before any
    work, not when its frame comes. The class ids are checked when the file is read."""
    shown = shown or str(path)
    try:
        with zipfile.ZipFile(path) as zf:
            keys = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
            key = labels_key(keys, shown)
            with zf.open(f"{key}.npy") as f:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(f)
    except _UNREADABLE as e:
        raise _unreadable(e, shown) from None
    _check_layout(shape, dtype, shown, labels)


def detect_layout(root: Path, shown: str) -> str:
    """Which layout ``root`` holds; a DataError naming both when it is neither (or not a folder)."""
    if root.is_file():
        raise DataError(f"{shown}: is a file; --pred takes the folder of predictions ({LAYOUT_HELP})")
    if not root.is_dir():
        raise DataError(f"{shown}: prediction folder not found; expected {LAYOUT_HELP}")
    with os.scandir(root) as it:
        entries = list(it)
    if any(e.is_file() and e.name.endswith(".npz") for e in entries):
        return "occ3d"
    for scene in (e for e in entries if e.is_dir()):
        with os.scandir(scene.path) as it:
            if any(s.is_dir() and os.path.isfile(os.path.join(s.path, "labels.npz")) for s in it):
                return "per-scene"
    raise DataError(f"{shown}: holds predictions in neither layout; expected {LAYOUT_HELP}")


@dataclass
class PredictionDir:
    """An indexed prediction folder: ``files`` maps sample token -> path, ``scenes`` token -> the
    scene folder it was found in (per-scene layout only). ``shown`` is how messages name the folder."""

    root: Path
    layout: str
    shown: str
    labels: LabelSet = OCC3D  # the label set its files are read in
    files: dict[str, Path] = field(default_factory=dict)
    scenes: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)  # entries that are not plain names (never read)

    @classmethod
    def open(cls, root: str | Path, shown: str | None = None, labels: LabelSet = OCC3D) -> "PredictionDir":
        root = Path(root)
        shown = shown if shown is not None else str(root)
        layout = detect_layout(root, shown)
        d = cls(root, layout, shown, labels)
        if layout == "occ3d":
            with os.scandir(root) as it:
                for e in it:
                    if e.is_file() and e.name.endswith(".npz"):
                        d._add(e.name[:-4], Path(e.path), None)
        else:
            with os.scandir(root) as it:
                for scene in sorted((e for e in it if e.is_dir()), key=lambda e: e.name):
                    with os.scandir(scene.path) as st:
                        for s in st:
                            f = os.path.join(s.path, "labels.npz")
                            if s.is_dir() and os.path.isfile(f):
                                d._add(s.name, Path(f), scene.name)
        return d

    def _add(self, token: str, path: Path, scene: str | None) -> None:
        if not _NAME.match(token) or (scene is not None and not _NAME.match(scene)):
            self.skipped.append(str(path.relative_to(self.root)))
            return
        if token in self.files:
            raise DataError(f"{self.shown}: sample {token} has two predictions ({self.relative(self.files[token])} "
                            f"and {path.relative_to(self.root)}); keep one")
        self.files[token] = path
        if scene is not None:
            self.scenes[token] = scene

    def relative(self, path: Path) -> str:
        return os.path.join(self.shown, str(path.relative_to(self.root)))

    def __contains__(self, token: str) -> bool:
        return token in self.files

    def __len__(self) -> int:
        return len(self.files)

    def load(self, token: str) -> np.ndarray:
        return self.read(token)[0]

    def read(self, token: str) -> tuple[np.ndarray, np.ndarray | None]:
        """(labels, flow or None) of ``token``'s file."""
        path = self.files.get(token)
        if path is None:
            raise DataError(f"{self.shown}: no prediction for sample {token} ({self.layout} layout); "
                            "write one, or choose frames that have one")
        return read_prediction_file(path, self.relative(path), self.labels)

    def check_headers(self, tokens) -> None:
        """``check_header`` of the files of ``tokens`` (those the folder holds), in order."""
        for token in tokens:
            path = self.files.get(token)
            if path is not None:
                check_header(path, self.relative(path), self.labels)

    def describe(self) -> str:
        skipped = f"; {len(self.skipped)} entries ignored (not plain sample tokens)" if self.skipped else ""
        return f"{self.shown}: {len(self)} predictions, {self.layout} layout{skipped}"


# --- writing -------------------------------------------------------------------------------------
def prediction_path(root: Path, layout: str, scene_name: str, token: str) -> Path:
    """Where ``token``'s prediction goes in ``layout`` (names checked: data never becomes a path)."""
    token = safe_name(token, "sample token")
    if Layout(layout) is Layout.occ3d:
        return root / f"{token}.npz"
    return root / safe_name(scene_name, "scene name") / token / "labels.npz"


def write_prediction(path: Path, labels: np.ndarray, label_set: LabelSet = OCC3D, flow: np.ndarray | None = None) -> None:
    """Write ``semantics`` (and ``flow`` when given) atomically (``occmodel.runtime.atomic``: a temporary
    name, renamed when complete)."""
    from occmodel.runtime import atomic

    arrays = {"semantics": check_labels(np.asarray(labels), str(path), label_set)}
    if flow is not None:
        arrays["flow"] = check_flow(np.asarray(flow), str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


# --- a directory as a prediction source ----------------------------------------------------------
@dataclass
class FilePrediction:
    """What ``occmodel.model.predictor.Prediction`` holds, for a file: labels only. Its own small type so
    that scoring a folder never imports torch (seconds on a busy machine)."""

    labels: np.ndarray
    fused: None = None
    levels: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    flow: np.ndarray | None = None  # (200,200,16,2) float32 m/s where the file holds `flow`


class DirectorySource:
    """A prediction directory behind the same ``predict(frame) -> Prediction`` call as the model.

    It has no fused input and no decoder levels (``decoder_depth`` 0): a file holds only labels."""

    kind = "directory"
    decoder_depth = 0
    needs_image = False  # scoring a directory never decodes a JPEG

    def __init__(self, root: str | Path, name: str | None = None, shown: str | None = None, labels: LabelSet = OCC3D):
        self.dir = PredictionDir.open(root, shown, labels)
        self.name = name or Path(root).name or str(root)

    @property
    def description(self) -> str:
        return f"predictions from {self.dir.shown} ({self.dir.layout} layout, {len(self.dir)} files)"

    def predict(self, frame) -> FilePrediction:
        t0 = time.perf_counter()
        labels, flow = self.dir.read(frame.sample_token)
        dt = time.perf_counter() - t0
        return FilePrediction(labels, timings={"read": dt, "total": dt}, flow=flow)

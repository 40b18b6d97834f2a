"""The occupancy-and-flow track's submission file: a gzip-compressed pickle of plain data.

``{"method", "team", "authors", "e-mail", "institution / company", "country / region": str,
"results": {sample_token: {"pcd_cls": (N,) uint8, "pcd_dist": (N,) float16, "pcd_flow": (N, 2)
float16}}}``, one entry per ray in the reference's order (``occmodel.eval.rayiou``: origin-major, 14,040
directions per origin): the class of the first voxel the ray meets that is not free (free when none),
the distance in metres at which it leaves that voxel, and that voxel's flow (0 where the ray meets
nothing). The track's own writer stores ``pcd_cls`` as int8; both are read.

Reading never runs code from the file: the unpickler builds only builtin containers and scalars and
numpy arrays and dtypes, and refuses any other global before it is built.
"""

from __future__ import annotations

import gzip
import io
import pickle
import zlib
from pathlib import Path

import numpy as np

from occmodel.data.labelsets import LabelSet
from occmodel.eval import rayiou
from occmodel.runtime import atomic
from occmodel.runtime.errors import DataError

FIELDS = ("method", "team", "authors", "e-mail", "institution / company", "country / region")
CLS_DTYPES = (np.dtype(np.uint8), np.dtype(np.int8))

# What numpy's own pickles name: an array is rebuilt by _reconstruct(ndarray, shape, dtype code) and
# its state; a scalar by scalar(dtype, bytes); protocol 2 pickles spell bytes as _codecs.encode(str).
_ALLOWED = {
    ("builtins", "dict"),  # how write() streams 'results' (an empty dict, then its items)
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("_codecs", "encode"),
}


class _DataOnly(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"{module}.{name}")
        return super().find_class(module, name)


def frame_entry(pred_labels, pred_flow, origins, labels: LabelSet) -> dict:
    """One keyframe's ``results`` entry: every ray cast through the predicted volume."""
    dirs = rayiou.ray_directions()
    lab, dep, idx = (x.cpu().numpy() for x in rayiou.cast(pred_labels, origins, dirs, free=labels.free, index=True))
    flow = np.zeros((len(lab), 2), np.float32)
    if pred_flow is not None:
        hit = lab != labels.free
        flow[hit] = np.asarray(pred_flow, np.float32).reshape(-1, 2)[idx[hit]]
    return {"pcd_cls": lab.astype(np.uint8), "pcd_dist": dep.astype(np.float16), "pcd_flow": flow.astype(np.float16)}


class _Streamed:
    """Pickles as a dict whose items come from an iterator as they are written: val's 6,019 entries
    (~0.8 MB each) are never all in memory. Loads as a plain dict with any unpickler."""

    def __init__(self, items):
        self.items = items

    def __reduce__(self):
        return dict, (), None, None, self.items


def write(path: str | Path, header: dict, results) -> None:
    """The submission file at ``path``, atomically (a temporary name renamed when complete).
    ``results``: a dict, or an iterator of (sample token, entry) consumed while the file is written."""
    items = iter(results.items()) if isinstance(results, dict) else iter(results)
    obj = {**{k: str(header.get(k) or "") for k in FIELDS}, "results": _Streamed(items)}

    def dump(tmp: Path) -> None:
        with gzip.open(tmp, "wb", compresslevel=6) as f:
            p = pickle.Pickler(f, protocol=4)
            p.fast = True  # no memo: written entries are not kept alive (the data holds no cycles)
            p.dump(obj)

    atomic.write_with(path, dump, str(path))


def load(path: str | Path, shown: str | None = None) -> dict:
    """A submission file as plain data, or one DataError line: not found, not gzip, not a pickle, or a
    pickle that names anything but containers, scalars and numpy arrays (refused unbuilt)."""
    path = Path(path)
    shown = shown or str(path)
    try:
        with gzip.open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise DataError(f"{shown}: not found") from None
    except IsADirectoryError:
        raise DataError(f"{shown}: is a folder; --check takes the submission file (.gz)") from None
    except (gzip.BadGzipFile, EOFError, zlib.error) as e:
        raise DataError(f"{shown}: not a gzip file ({e}); the track takes a gzip-compressed pickle") from None
    except OSError as e:
        raise DataError(f"{shown}: cannot be read ({e.strerror or e})") from None
    try:
        obj = _DataOnly(io.BytesIO(raw)).load()
    except pickle.UnpicklingError as e:
        text = str(e)
        if "." in text and " " not in text:
            raise DataError(f"{shown}: the pickle names {text}, which is not plain data; refused without loading it") from None
        raise DataError(f"{shown}: not a readable pickle ({text})") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError) as e:
        raise DataError(f"{shown}: not a readable pickle ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise DataError(f"{shown}: holds a {type(obj).__name__}; a submission is a dict with 'results' and {', '.join(FIELDS)}")
    return obj


def check(obj: dict, shown: str, rays: dict[str, int], labels: LabelSet) -> None:
    """Every field, every token of ``rays`` (token -> its number of rays) and each entry's shapes, dtypes
    and value ranges; the first fault found as one DataError line naming it."""
    missing = [k for k in (*FIELDS, "results") if k not in obj]
    if missing:
        raise DataError(f"{shown}: no {', '.join(repr(k) for k in missing)} field; a submission holds 'results' and {', '.join(FIELDS)}")
    bad = [k for k in FIELDS if not isinstance(obj[k], str)]
    if bad:
        raise DataError(f"{shown}: field {bad[0]!r} is a {type(obj[bad[0]]).__name__}, expected text")
    results = obj["results"]
    if not isinstance(results, dict):
        raise DataError(f"{shown}: 'results' is a {type(results).__name__}, expected a dict sample token -> entry")
    absent = [t for t in rays if t not in results]
    if absent:
        raise DataError(f"{shown}: {len(absent)} of the {len(rays)} keyframes have no entry in 'results' (first: sample token {absent[0]})")
    for token, n in rays.items():
        check_entry(results[token], f"{shown}: sample token {token}", n, labels)


def check_entry(entry, where: str, n: int, labels: LabelSet) -> None:
    if not isinstance(entry, dict):
        raise DataError(f"{where}: entry is a {type(entry).__name__}, expected a dict with pcd_cls, pcd_dist, pcd_flow")
    want = {"pcd_cls": ((n,), "uint8 (or int8)"), "pcd_dist": ((n,), "float16"), "pcd_flow": ((n, 2), "float16")}
    for key, (shape, dtype) in want.items():
        arr = entry.get(key)
        if not isinstance(arr, np.ndarray):
            raise DataError(f"{where}: {key} is {'missing' if arr is None else 'a ' + type(arr).__name__}, expected a {dtype} array")
        ok = arr.dtype in CLS_DTYPES if key == "pcd_cls" else arr.dtype == np.float16
        if not ok:
            raise DataError(f"{where}: {key} has dtype {arr.dtype}, expected {dtype}")
        if arr.shape != shape:
            if arr.ndim and arr.shape[0] != n:
                raise DataError(f"{where}: {key} holds {arr.shape[0]} rays, expected {n} ({n // len(rayiou.ray_directions())} "
                                f"origins x {len(rayiou.ray_directions())} directions)")
            raise DataError(f"{where}: {key} has shape {arr.shape}, expected {shape}")
    cls = entry["pcd_cls"].astype(np.int64)
    if cls.size and (cls.min() < 0 or cls.max() > labels.free):
        raise DataError(f"{where}: pcd_cls holds class ids {int(cls.min())}..{int(cls.max())}, expected 0..{labels.free} "
                        f"({labels.title}, {labels.free} = free)")
    for key in ("pcd_dist", "pcd_flow"):
        finite = np.isfinite(entry[key])
        if not finite.all():
            raise DataError(f"{where}: {key} holds {int((~finite).sum())} values that are not finite")

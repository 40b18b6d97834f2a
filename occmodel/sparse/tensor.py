"""`SparseTensor` (coordinates + features + tensor stride) and the `CoordinateCache` its layers share.

Conventions (MinkowskiEngine's):
- ``coords`` (N,4) torch.long rows [batch, x, y, z] in FINEST-grid units; at tensor stride s every x/y/z is
  a multiple of s on its axis, and the site covers the finest cells [c, c + s) (c is its lowest corner);
- at tensor stride s the equivalent dense grid is X/sx by Y/sy by Z/sz with cell index c // s.
Duplicate coordinates are rejected (ValueError) when a tensor is built by the user: a sparse tensor is a
set of sites, and silently merging two rows would hide a bug upstream.
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING, Callable

import torch

from .backend import get_backend
from .backend.kmap import as_stride, building

if TYPE_CHECKING:
    from .backend.kmap import CoordIndex

# Neighbour lookups of kernels up to 3 per axis stay inside a box padded by 1 cell.
INDEX_PAD = (1, 1, 1)


class CoordinateCache:
    """Kernel maps and derived coordinate sets, built once per forward pass and reused.

    Entries are keyed by the identity of coordinate tensors (every tensor derived from the same
    coordinates shares the very same ``coords`` object) plus the layer geometry. The cache keeps the
    coordinate tensors it has seen alive so that their ids cannot be recycled while it exists; create
    one per forward pass (the default) or call :meth:`clear`.
    ``builds`` counts builds per kind, which shows whether maps are reused.
    """

    def __init__(self):
        self._entries: dict = {}
        self._alive: dict[int, torch.Tensor] = {}
        self.builds: Counter = Counter()

    def key_of(self, coords: torch.Tensor) -> int:
        self._alive[id(coords)] = coords
        return id(coords)

    def get(self, kind: str, key: tuple, build: Callable):
        full = (kind,) + key
        hit = self._entries.get(full)
        if hit is None:
            with building():
                hit = build()
            self._entries[full] = hit
            self.builds[kind] += 1
        return hit

    def put(self, kind: str, key: tuple, value) -> None:
        """Register an entry built elsewhere (a downsampling map doubles as its transposed conv's)."""
        self._entries.setdefault((kind,) + key, value)

    def index(self, coords: torch.Tensor, stride, pad=INDEX_PAD) -> "CoordIndex":
        """The lookup index of a coordinate set (built at most once, by the backend)."""
        return self.get("index", (self.key_of(coords), tuple(stride), tuple(pad)),
                        lambda: get_backend().coord_index(coords, stride, pad))

    def clear(self) -> None:
        self._entries.clear()
        self._alive.clear()


class SparseTensor:
    """Sparse features on a voxel grid.

    Args:
        coords: (N,4) long [batch, x, y, z] in finest-grid units, multiples of ``stride`` per axis, no duplicates.
        feats: (N,C) float.
        stride: tensor stride, int or 3 ints (anisotropic allowed, e.g. (8,8,4)).
        cache: a shared :class:`CoordinateCache` (a new one when None).
        batch_size: explicit number of samples (default: max batch index + 1), for batches with empty samples.
    """

    __slots__ = ("coords", "feats", "stride", "cache", "_batch_size")

    def __init__(self, coords, feats, stride=(1, 1, 1), cache=None, batch_size=None, _trusted=False):
        self.stride = as_stride(stride)
        self.cache = cache if cache is not None else CoordinateCache()
        self._batch_size = None if batch_size is None else int(batch_size)
        if _trusted:
            self.coords, self.feats = coords, feats
            return
        coords = torch.as_tensor(coords)
        feats = torch.as_tensor(feats)
        if coords.dim() != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must be (N,4) [batch, x, y, z], got shape {tuple(coords.shape)}")
        if coords.dtype != torch.long:
            if coords.dtype.is_floating_point:
                raise ValueError("coords must be integers (torch.long), got a floating-point tensor")
            coords = coords.long()
        if feats.dim() != 2 or feats.shape[0] != coords.shape[0]:
            raise ValueError(
                f"feats must be (N,C) with N = len(coords) = {coords.shape[0]}, got shape {tuple(feats.shape)}"
            )
        if feats.device != coords.device:
            raise ValueError(f"coords are on {coords.device} but feats on {feats.device}; move both to one device")
        with building():  # validation reads coordinates back to the host, like any coordinate work
            if coords.shape[0]:
                if bool((coords[:, 0] < 0).any()):
                    raise ValueError("batch indices (coords[:, 0]) must be >= 0")
                s = torch.tensor(self.stride, device=coords.device)
                if bool((coords[:, 1:] % s != 0).any()):
                    raise ValueError(f"coords must be multiples of the tensor stride {self.stride} on every axis")
            self.coords, self.feats = coords, feats
            # The index doubles as the duplicate check and is reused by the first submanifold conv.
            if self.cache.index(coords, self.stride).has_duplicates:
                raise ValueError("coords contain duplicate rows; merge them first (e.g. torch.unique + index_add on feats)")

    # --- shape ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.coords.shape[0]

    @property
    def device(self) -> torch.device:
        return self.feats.device

    @property
    def batch_size(self) -> int:
        if self._batch_size is not None:
            return self._batch_size
        with building():
            return int(self.coords[:, 0].max()) + 1 if len(self) else 0

    @batch_size.setter
    def batch_size(self, value: int | None) -> None:
        self._batch_size = None if value is None else int(value)

    def __repr__(self) -> str:
        return f"SparseTensor(N={len(self)}, C={self.feats.shape[1]}, stride={self.stride}, device={self.device})"

    # --- derivation ----------------------------------------------------------------------------
    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """Same coordinates, stride and cache; new (N,C') features."""
        if feats.dim() != 2 or feats.shape[0] != len(self):
            raise ValueError(f"replace: feats must be (N,C) with N = {len(self)}, got shape {tuple(feats.shape)}")
        return SparseTensor(self.coords, feats, self.stride, self.cache, self._batch_size, _trusted=True)

    def derive(self, coords: torch.Tensor, feats: torch.Tensor, stride) -> "SparseTensor":
        """A tensor with coordinates produced by this package (known to be valid, so not re-checked)."""
        return SparseTensor(coords, feats, stride, self.cache, self._batch_size, _trusted=True)

    def to(self, device) -> "SparseTensor":
        """The same tensor on ``device`` (a new coordinate object, hence a new cache there)."""
        device = torch.device(device)
        if device == self.coords.device and device == self.feats.device:
            return self
        return SparseTensor(self.coords.to(device), self.feats.to(device), self.stride, None, self._batch_size,
                            _trusted=True)

    def to_dense(self, spatial_shape) -> torch.Tensor:
        """(B,C,ceil(X/sx),ceil(Y/sy),ceil(Z/sz)) dense grid, zeros at inactive cells; spatial_shape at FINEST
        resolution (e.g. (200,200,16)). Ceil: a coarse cell that covers the grid only in part still exists."""
        shape = [-(-int(v) // s) for v, s in zip(spatial_shape, self.stride)]
        cells = self.coords[:, 1:] // torch.tensor(self.stride, device=self.coords.device)
        if len(self):
            bad = (cells < 0).any(1) | (cells >= torch.tensor(shape, device=cells.device)).any(1)
            if bool(bad.any()):
                raise ValueError(
                    f"{int(bad.sum())} sites lie outside spatial_shape {tuple(spatial_shape)} (finest-grid units); "
                    "pass a larger shape"
                )
        dense = self.feats.new_zeros((self.batch_size, *shape, self.feats.shape[1]))
        dense[self.coords[:, 0], cells[:, 0], cells[:, 1], cells[:, 2]] = self.feats
        return dense.permute(0, 4, 1, 2, 3).contiguous()

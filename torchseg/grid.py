"""Voxel grids and volumes.

Voxel [i, j, k] has its centre at ``origin + voxel_size * (i, j, k)``, index order
x, y, z (FORMAT.md). A grid is device-free (plain floats); a ``Volume`` pairs a grid
with an occupancy tensor (X, Y, Z) bool on some device.

The voxel a point lands in is the one whose cell ``[i - 1/2, i + 1/2)`` (per axis, in
voxel units) holds it: index ``floor(x + 1/2)``, halves round up (``nearest_index``,
``VoxelGrid.voxel_of``). The scorer and the segmentation's voxel tests share this rule.

``dilate`` is the one dilation of voxel masks (the hull's surface band, the motion search's
shell and deep interior, the segmentation's neighbours of a region).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import ShapeError, check_shape

#: what ``nearest_index`` adds before flooring; kernels that fold it into an affine map add it there
HALF = 0.5


def nearest_index(index: torch.Tensor) -> torch.Tensor:
    """The voxel a point at continuous voxel coordinates index (*, 3) lands in: ``floor(index + 1/2)``, float.

    Halves round up (not to even, as ``torch.round`` does), so every point of the cell
    ``[i - 1/2, i + 1/2)`` lands in voxel i. Not clamped to any grid.
    """
    return torch.floor(index + HALF)


def dilate(mask: torch.Tensor, radius: float, ball: bool = False) -> torch.Tensor:
    """(..., X, Y, Z) bool: the voxels within ``radius`` voxels of a voxel of ``mask`` (..., X, Y, Z) bool.

    Distance in L-infinity (the (2r + 1)^3 cube around each voxel, r = ``floor(radius)``), or
    with ``ball`` Euclidean (the voxels of the cube within ``radius`` of its centre). Beyond
    the volume is empty; ``radius`` below 1 leaves ``mask`` as it is. An erosion is
    ``~dilate(~mask, r)`` (beyond the volume then counts as inside).

    Computed as ORs of shifted slices on the bool volume: the cube separably, one axis after
    the other; the ball as, for each column offset (dx, dy) inside it, the z-dilation by the
    ball's half-height there, shifted by (dx, dy). On the CPU that is 50-100x faster than a
    3-D pooling or convolution of the float volume.
    """
    r = int(math.floor(radius + 1e-9))
    if r < 1:
        return mask
    if not ball:
        return window_or(mask, r, r)
    by_height: dict[int, torch.Tensor] = {}
    grown = torch.zeros_like(mask)
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            rest = radius * radius + 1e-6 - dx * dx - dy * dy
            if rest < 0:
                continue
            h = int(math.floor(math.sqrt(rest)))
            if h not in by_height:
                by_height[h] = _grown_along(mask, -1, h, h, torch.Tensor.logical_or_)
            _combine_shifted(grown, by_height[h], (dx, dy, 0), torch.Tensor.logical_or_)
    return grown


def max_filter(volume: torch.Tensor, radius: int) -> torch.Tensor:
    """(N, 1, X, Y, Z) float: the largest value of ``volume`` (N, 1, X, Y, Z) float within L-infinity distance
    ``radius`` (an int >= 1) of each voxel; beyond the volume counts as -inf. Separable, by shifted slices."""
    return _separable(volume, int(radius), int(radius), lambda a, b: torch.maximum(a, b, out=a))


def window_or(mask: torch.Tensor, before: int, after: int) -> torch.Tensor:
    """(..., X, Y, Z) bool: out[p] = OR of ``mask`` over the box p - before .. p + after on each of the last
    three axes (beyond the volume: empty), by ORs of shifted slices, one axis after the other."""
    return _separable(mask, before, after, torch.Tensor.logical_or_)


def _separable(volume: torch.Tensor, before: int, after: int, combine) -> torch.Tensor:
    """``combine`` (in place, a <- a op b) over the offsets -before..after on each of the last three axes."""
    for axis in (-3, -2, -1):
        volume = _grown_along(volume, axis, before, after, combine)
    return volume


def _grown_along(volume: torch.Tensor, axis: int, before: int, after: int, combine) -> torch.Tensor:
    """A new tensor: ``combine`` of ``volume`` over the offsets -before..after along ``axis`` (beyond it: nothing)."""
    out = volume.clone()
    n = volume.shape[axis]
    for d in range(1, min(before, n - 1) + 1):  # out[i] with volume[i - d]
        combine(out.narrow(axis, d, n - d), volume.narrow(axis, 0, n - d))
    for d in range(1, min(after, n - 1) + 1):  # out[i] with volume[i + d]
        combine(out.narrow(axis, 0, n - d), volume.narrow(axis, d, n - d))
    return out


def _combine_shifted(out: torch.Tensor, src: torch.Tensor, shift: tuple[int, int, int], combine) -> None:
    """``out[p] = combine(out[p], src[p - shift])`` over the last three axes, where p - shift is inside."""
    dst_view, src_view = out, src
    for axis, d in zip((-3, -2, -1), shift, strict=True):
        n = out.shape[axis]
        if abs(d) >= n:
            return
        dst_view = dst_view.narrow(axis, max(d, 0), n - abs(d))
        src_view = src_view.narrow(axis, max(-d, 0), n - abs(d))
    combine(dst_view, src_view)


@dataclass(frozen=True)
class VoxelGrid:
    """A regular grid: ``origin`` is the world centre of voxel [0, 0, 0], in metres."""

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        if not (self.voxel_size > 0 and math.isfinite(self.voxel_size)):
            raise ShapeError(f"voxel_size: expected a positive finite number, got {self.voxel_size}")
        if len(self.shape) != 3 or any(int(s) < 1 for s in self.shape):
            raise ShapeError(f"shape: expected three positive sizes (X, Y, Z), got {self.shape}")
        if len(self.origin) != 3 or not all(math.isfinite(o) for o in self.origin):
            raise ShapeError(f"origin: expected three finite numbers, got {self.origin}")
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        object.__setattr__(self, "voxel_size", float(self.voxel_size))

    @classmethod
    def from_bounds(cls, lo, hi, voxel_size: float) -> VoxelGrid:
        """The grid of voxel centres covering the box [lo, hi] (3,) each, at ``voxel_size``."""
        lo = [float(v) for v in lo]
        hi = [float(v) for v in hi]
        if any(h <= l for l, h in zip(lo, hi)):
            raise ShapeError(f"bounds: expected min < max on every axis, got min {lo}, max {hi}")
        shape = tuple(max(1, int(math.floor((h - l) / voxel_size + 1e-9)) + 1) for l, h in zip(lo, hi))
        return cls(tuple(lo), voxel_size, shape)

    @property
    def numel(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def upper(self) -> tuple[float, float, float]:
        """World centre of the last voxel [X-1, Y-1, Z-1]."""
        return tuple(o + self.voxel_size * (s - 1) for o, s in zip(self.origin, self.shape))

    def origin_tensor(self, device=None, dtype=torch.float32) -> torch.Tensor:
        return torch.tensor(self.origin, device=device, dtype=dtype)

    def centres(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """World centres of all voxels, (X, Y, Z, 3)."""
        axes = [
            o + self.voxel_size * torch.arange(s, device=device, dtype=dtype)
            for o, s in zip(self.origin, self.shape)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)

    def index_to_world(self, ijk: torch.Tensor) -> torch.Tensor:
        """Voxel indices (*, 3) (int or float) to world points (*, 3)."""
        check_shape("ijk", ijk, ("*", 3))
        dtype = ijk.dtype if ijk.is_floating_point() else torch.float32
        return self.origin_tensor(ijk.device, dtype) + self.voxel_size * ijk.to(dtype)

    def world_to_index(self, xyz: torch.Tensor) -> torch.Tensor:
        """World points (*, 3) to continuous voxel coordinates (*, 3); round for the nearest voxel."""
        check_shape("xyz", xyz, ("*", 3))
        return (xyz - self.origin_tensor(xyz.device, xyz.dtype)) / self.voxel_size

    def voxel_of(self, xyz: torch.Tensor) -> torch.Tensor:
        """Indices (*, 3) long of the voxels world points (*, 3) land in (``nearest_index``); not clamped."""
        return nearest_index(self.world_to_index(xyz)).long()

    def subdivide(self, factor: int) -> VoxelGrid:
        """The grid ``factor`` times finer whose voxels tile the same cells.

        Coarse voxel [i] covers fine voxels [factor*i, factor*i + factor - 1].
        """
        fine = self.voxel_size / factor
        origin = tuple(o - self.voxel_size / 2 + fine / 2 for o in self.origin)
        return VoxelGrid(origin, fine, tuple(s * factor for s in self.shape))


@dataclass(frozen=True)
class Volume:
    """A grid and its occupancy (X, Y, Z) bool."""

    grid: VoxelGrid
    occupancy: torch.Tensor

    def __post_init__(self):
        check_shape("occupancy", self.occupancy, self.grid.shape)
        if self.occupancy.dtype != torch.bool:
            raise ShapeError(f"occupancy: expected dtype torch.bool, got {self.occupancy.dtype}")

    def to(self, device) -> Volume:
        return Volume(self.grid, self.occupancy.to(device))

    @property
    def count(self) -> int:
        return int(self.occupancy.sum())

    def points(self, dtype=torch.float32) -> torch.Tensor:
        """World centres of the occupied voxels, (V, 3)."""
        return self.grid.index_to_world(self.occupancy.nonzero().to(dtype))

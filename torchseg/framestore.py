"""Every frame's volume kept compactly, so that a long capture's hulls grow with their surfaces, not F x grid.

``FrameStore`` maps a frame to an (X, Y, Z) tensor and keeps each as small as it goes without
loss: a bool volume cropped to the box of its True voxels and bit-packed (one bit a voxel of
the box), a float volume whose values are multiples of 1/``levels`` in [0, 1] (the hull's inside
fractions: ``levels`` = supersample^3) cropped to its nonzero box at one byte a voxel, anything
else as given. ``store[k]`` decodes frame k into a new dense tensor equal to what was stored, on
its device. ``carve_frames`` carves a scene's hulls and fractions frame batch by frame batch into
two stores, so no (F, X, Y, Z) tensor is ever held.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, MutableMapping
from typing import NamedTuple

import torch

from . import hull
from .errors import ShapeError, TorchsegWarning
from .grid import VoxelGrid
from .hull import HullConfig
from .scene import Scene

_BITS = (1, 2, 4, 8, 16, 32, 64, 128)
#: Decoded frames a store keeps for ``FrameStore.shared``.
_SHARED = 4


class _Entry(NamedTuple):
    kind: str
    """"bits" (bool, packed), "bytes" (float, quantised to 1/levels) or "raw" (as given)"""
    shape: tuple[int, int, int]
    box: tuple[tuple[int, int], ...]
    """(start, stop) per axis of the region ``data`` holds; the rest of the volume is zero"""
    data: torch.Tensor
    dtype: torch.dtype
    levels: int | None


class FrameStore(MutableMapping):
    """frame (int) -> volume (X, Y, Z) tensor, each stored bit-packed or quantised and cropped.

    levels: the denominator of float volumes' values (fractions of supersample^3 sub-voxels, at most 255);
    None keeps float volumes as given. ``len(store)`` counts the frames, ``store.shape`` is (F, X, Y, Z) for
    volumes of one shape, ``store.nbytes`` the bytes held.
    """

    def __init__(self, entries=None, levels: int | None = None):
        if levels is not None and not (isinstance(levels, int) and 1 <= levels <= 255):
            raise ShapeError(f"levels: expected an integer in 1..255 or None, got {levels!r}")
        self.levels = levels
        self._frames: dict[int, _Entry] = {}
        self._shared: dict[int, tuple[_Entry, torch.Tensor, int]] = {}  # frame -> (entry, decoded, its version)
        for k, volume in (entries or {}).items():
            self[k] = volume

    def __setitem__(self, frame: int, volume: torch.Tensor) -> None:
        if not isinstance(volume, torch.Tensor) or volume.dim() != 3:
            got = tuple(volume.shape) if isinstance(volume, torch.Tensor) else type(volume).__name__
            raise ShapeError(f"volume: expected shape (X, Y, Z), got {got}")
        self._frames[int(frame)] = _encode(volume, self.levels)

    def __getitem__(self, frame: int) -> torch.Tensor:
        try:
            entry = self._frames[int(frame)]
        except KeyError:
            raise KeyError(frame) from None
        return _decode(entry)

    def shared(self, frame: int) -> torch.Tensor:
        """``store[frame]`` for a reader that does not modify it: the same tensor while the frame is unchanged.

        The last ``_SHARED`` frames read so are kept decoded; a frame stored again, or a kept tensor
        changed in place (its version counter moved), is decoded afresh. Repeated searches of one frame
        then neither decode it again nor rebuild the scoring tables keyed by the tensor.
        """
        frame = int(frame)
        entry = self._frames.get(frame)
        if entry is None:
            raise KeyError(frame)
        hit = self._shared.pop(frame, None)
        if hit is None or hit[0] is not entry or hit[1]._version != hit[2]:
            volume = _decode(entry)
            hit = (entry, volume, volume._version)
        self._shared[frame] = hit  # most recent last
        while len(self._shared) > _SHARED:
            self._shared.pop(next(iter(self._shared)))
        return hit[1]

    def __delitem__(self, frame: int) -> None:
        del self._frames[int(frame)]
        self._shared.pop(int(frame), None)

    def __contains__(self, frame) -> bool:
        """Whether ``store[frame]`` holds a volume, without decoding it (``Mapping``'s test would)."""
        try:
            return int(frame) in self._frames
        except (TypeError, ValueError):
            return False

    def __iter__(self) -> Iterator[int]:
        return iter(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def shape(self) -> tuple[int, ...]:
        shapes = {entry.shape for entry in self._frames.values()}
        if len(shapes) != 1:
            raise ShapeError(f"shape: the store holds volumes of {len(shapes)} shapes, expected one")
        return (len(self), *shapes.pop())

    @property
    def nbytes(self) -> int:
        return sum(e.data.numel() * e.data.element_size() for e in self._frames.values())

    def crop(self, lo, hi) -> FrameStore:
        """The store of every volume cropped to [lo, hi) (3 ints each), whose outside must be zero."""
        out = FrameStore(levels=self.levels)
        shape = tuple(int(b) - int(a) for a, b in zip(lo, hi))
        for k, e in self._frames.items():
            if e.kind == "raw":
                out[k] = e.data[tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))]
                continue
            empty = any(a == b for a, b in e.box)
            if not empty and any(a < l or b > h for (a, b), l, h in zip(e.box, lo, hi)):
                raise ShapeError(f"crop: frame {k} has content outside the box {tuple(lo)}..{tuple(hi)}")
            box = ((0, 0),) * 3 if empty else tuple((a - int(l), b - int(l)) for (a, b), l in zip(e.box, lo))
            out._frames[k] = e._replace(shape=shape, box=box)
        return out


def _box(mask: torch.Tensor) -> tuple[tuple[int, int], ...]:
    """(start, stop) per axis of the True voxels of mask (X, Y, Z) bool; ((0, 0),) * 3 if none."""
    index = mask.nonzero()
    if not len(index):
        return ((0, 0),) * 3
    lo, hi = index.min(0).values.tolist(), (index.max(0).values + 1).tolist()
    return tuple(zip(lo, hi))


def _encode(volume: torch.Tensor, levels: int | None) -> _Entry:
    shape = tuple(volume.shape)
    if volume.dtype == torch.bool:
        box = _box(volume)
        crop = volume[tuple(slice(a, b) for a, b in box)].reshape(-1)
        crop = torch.cat([crop, crop.new_zeros((-crop.numel()) % 8)]).view(-1, 8).to(torch.uint8)  # (n/8, 8)
        weights = torch.tensor(_BITS, dtype=torch.uint8, device=volume.device)
        return _Entry("bits", shape, box, (crop * weights).sum(1, dtype=torch.uint8), volume.dtype, None)
    if levels is not None and volume.is_floating_point():
        q = torch.round(volume * levels)
        # kept only where decoding gives back every value bit for bit
        if bool(((q >= 0) & (q <= levels)).all()) and torch.equal(q.to(torch.uint8).to(volume.dtype) / levels,
                                                                   volume):
            box = _box(q != 0)
            crop = q[tuple(slice(a, b) for a, b in box)].to(torch.uint8).contiguous()
            return _Entry("bytes", shape, box, crop, volume.dtype, levels)
    return _Entry("raw", shape, tuple((0, n) for n in shape), volume, volume.dtype, None)


def _decode(e: _Entry) -> torch.Tensor:
    if e.kind == "raw":
        return e.data
    out = torch.zeros(e.shape, dtype=e.dtype, device=e.data.device)
    sizes = [b - a for a, b in e.box]
    if not math.prod(sizes):
        return out
    region = tuple(slice(a, b) for a, b in e.box)
    if e.kind == "bits":
        weights = torch.tensor(_BITS, dtype=torch.uint8, device=e.data.device)
        out[region] = ((e.data[:, None] & weights) != 0).view(-1)[:math.prod(sizes)].view(sizes)
    else:
        out[region] = e.data.to(e.dtype) / e.levels
    return out


def carve_frames(scene: Scene, grid: VoxelGrid, config: HullConfig | None = None, batch: int | None = None,
                 ) -> tuple[VoxelGrid, FrameStore, FrameStore | None]:
    """``hull.visual_hulls``, ``hull.crop_to_occupied`` and ``hull.visual_hull_fractions`` of every frame of
    ``scene``, ``batch`` frames at a time (default: as many as ``config.chunk_bytes`` holds densely), into stores.

    Returns the cropped grid, the hulls (frame -> (X, Y, Z) bool) and the inside fractions (frame -> (X, Y, Z)
    float32; None without ``config.fractions``, or when storing them would pass ``config.max_grid_bytes``: then
    with a warning, and the motion searches score against the binary hulls). Frame for frame equal to the dense
    functions; an empty hull raises ``visual_hulls``' error.
    """
    if not isinstance(scene, Scene):
        raise ShapeError(f"scene: expected a torchseg.Scene, got {type(scene).__name__}")
    config = config or HullConfig()
    F = scene.frames
    absent = scene.absent
    hulls = FrameStore()
    union = torch.zeros(grid.shape, dtype=torch.bool, device=scene.device)
    for b in _batches(F, batch or max(1, config.chunk_bytes // grid.numel)):
        h = hull.carve(scene.cameras, scene.silhouettes[b], grid, config, None if absent is None else absent[b])
        if not bool(h.flatten(1).any(1).all()):
            hull.visual_hulls(scene, grid, config)  # raises the error that names the frames and silhouettes
        union |= h.any(0)
        for i, volume in enumerate(h):
            hulls[b.start + i] = volume
    cropped, _ = hull.crop_to_occupied(grid, union[None])
    lo = [round((c - o) / grid.voxel_size) for c, o in zip(cropped.origin, grid.origin)]
    hulls = hulls.crop(lo, [a + n for a, n in zip(lo, cropped.shape)])
    if not config.fractions:
        return cropped, hulls, None
    levels = config.supersample**3
    fractions = FrameStore(levels=levels if levels <= 255 else None)
    for b in _batches(F, batch or max(1, config.chunk_bytes // (5 * cropped.numel))):
        h = torch.stack([hulls[k] for k in range(b.start, b.stop)])
        frac = hull.occupancy_fractions(scene.cameras, scene.silhouettes[b], cropped, config, hulls=h,
                                        absent=None if absent is None else absent[b])
        for i, volume in enumerate(frac):
            fractions[b.start + i] = volume
        if hulls.nbytes + fractions.nbytes > config.max_grid_bytes:
            warnings.warn(f"hull: the inside fractions of {F} frames pass hull.max_grid_bytes = "
                          f"{config.max_grid_bytes / 2**30:.2f} GiB with the hulls; dropped (the motion searches "
                          "score against the binary hulls)", TorchsegWarning, stacklevel=2)
            return cropped, hulls, None
    return cropped, hulls, fractions


def compact_state(state, levels: int | None) -> None:
    """Keep a segmentation state's per-frame hulls, tolerance tables and fractions in stores from now on."""
    state.hulls = FrameStore(state.hulls)
    state.targets = FrameStore(state.targets)
    state.occupancy = FrameStore(state.occupancy, levels)


def _batches(n: int, step: int) -> list[slice]:
    return [slice(s, min(s + step, n)) for s in range(0, n, step)]

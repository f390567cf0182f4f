"""What the accumulation holds between folds: the segments (``Segment``), the state
(``SegmentationState``, made by ``start``), the stage's result (``Segmentation``), and the small
helpers every step shares."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..framestore import FrameStore
from ..grid import VoxelGrid
from ..motion import RigidMotion
from ..triangulation import Tracks
from .config import AMBIGUOUS, UNASSIGNED


@dataclass
class Segment:
    """One segment while frames are folded: its points and its motion per folded frame."""

    id: int
    points: tuple[int, ...]
    """indices into the tracks' points (empty: found as unclaimed volume)"""
    motions: dict[int, RigidMotion] = field(default_factory=dict)
    """frame -> frame_k_from_ref ()"""
    scores: dict[int, float] = field(default_factory=dict)
    skipped: set[int] = field(default_factory=set)
    """folded frames whose motion this segment's core rejected"""
    core: torch.Tensor | None = None
    """(V,) bool: the hull voxels at its points (or its origin region), which seed its mask"""
    origin: torch.Tensor | None = None
    """(V,) bool over the reference hull voxels: the unclaimed region a point-less segment was found as"""
    guesses: dict[int, RigidMotion] = field(default_factory=dict)
    """frame -> motion of the segment this one came from (a split or a joined point), a start for its searches"""


@dataclass
class SegmentationState:
    """What the accumulation holds between folds (see ``start``, ``fold_frame``, ``finish``)."""

    grid: VoxelGrid
    reference_frame: int
    ref_hull: torch.Tensor
    """(X, Y, Z) bool"""
    hull_index: torch.Tensor
    """(V, 3) long: indices of the reference hull voxels"""
    hull_points: torch.Tensor
    """(V, 3): their world centres"""
    tracks: Tracks
    segments: list[Segment]
    folded: list[int]
    """frames folded so far, in order (the reference first)"""
    masks: torch.Tensor
    """(S, V) bool candidate masks over the reference hull voxels"""
    next_id: int = 1
    created: int = 0
    consistency: dict = field(default_factory=dict)
    """(segment id, frame, strict) -> (V,) bool cache of the tolerant and the strict consistency tests"""
    reduced: dict = field(default_factory=dict)
    """(segment id, strict) -> its consistency rows ANDed over its accepted frames so far (``_and_over_accepted``)"""
    hulls: dict = field(default_factory=dict)
    """frame -> hull (X, Y, Z) bool of each folded frame"""
    targets: dict = field(default_factory=dict)
    """frame -> ``tolerance_table`` of that hull"""
    tolerance: int = 1
    """the tolerance (voxels) of those tables, the capture's (``choose_tolerance``)"""
    noise: dict = field(default_factory=dict)
    """frame -> its hull noise as ``choose_tolerance`` measured it (the share outside per tolerance), or None"""
    occupancy: dict = field(default_factory=dict)
    """frame -> (X, Y, Z) float fraction of each voxel inside the hull, the motion searches' target, where given"""

    exclusive: torch.Tensor | None = None
    """(S, V) bool: ``masks`` after the tie-break of contested voxels (the labels); None: as ``masks``"""

    @property
    def claims(self) -> torch.Tensor:
        """(V,) how many segments' candidate masks claim each reference hull voxel."""
        return self.masks.sum(0)

    @property
    def label_masks(self) -> torch.Tensor:
        """(S, V) bool: the masks the labels come from (after the tie-break)."""
        return self.masks if self.exclusive is None else self.exclusive


@dataclass(frozen=True)
class Segmentation:
    """The segmented reference frame and every segment's motion (FORMAT.md run outputs)."""

    grid: VoxelGrid
    labels: torch.Tensor
    """(X, Y, Z) int16: -1 outside, 0 unassigned, -2 ambiguous, k segment k"""
    membership: torch.Tensor
    """(S, X, Y, Z) bool candidate masks, in the order of ``segment_ids``"""
    resolved: torch.Tensor
    """(X, Y, Z) int16: every hull voxel's segment from the resolution (-1 outside; see ``_resolve``)"""
    confidence: torch.Tensor
    """(X, Y, Z) float32 in [0, 1]: the margin by which that segment wins"""
    segment_ids: tuple[int, ...]
    segment_points: tuple[tuple[int, ...], ...]
    """(S,) point indices of each segment"""
    motions: RigidMotion
    """batch (S, F): frame_f_from_ref of each segment, every frame of the scene"""
    scores: torch.Tensor
    """(S, F): the overlap score of each motion against its frame's hull (1 at the reference)"""
    skipped: tuple[tuple[int, ...], ...]
    """(S,) frames whose motion was rejected by the segment's own voxels"""
    motion_confidence: torch.Tensor | None = None
    """(S, F) float32 in [0, 1]: how well the evidence supports each motion (``motion_check``); None: not checked"""
    flagged: torch.Tensor | None = None
    """(S, F) bool: motions the evidence could not support (``motion_check``); None: not checked"""
    replaced: torch.Tensor | None = None
    """(S, F) bool: flagged motions replaced by a better supported estimate (``motion_check``)"""
    undetermined: torch.Tensor | None = None
    """(S, F) bool: motions the evidence does not tell from the same motion turned a few degrees
    (``motion_check.undetermined_deg``); None: not checked"""

    @property
    def ambiguous_voxels(self) -> int:
        return int((self.labels == AMBIGUOUS).sum())

    @property
    def unassigned_voxels(self) -> int:
        return int((self.labels == UNASSIGNED).sum())

    def voxel_counts(self) -> tuple[int, ...]:
        """Voxels labelled with each segment id (exclusive claims)."""
        return tuple(int((self.labels == i).sum()) for i in self.segment_ids)


def start(ref_hull: torch.Tensor, grid: VoxelGrid, tracks: Tracks, reference_frame: int,
          clusters: tuple[tuple[int, ...], ...], ref_occupancy: torch.Tensor | None = None) -> SegmentationState:
    """The state before any frame is folded: one segment per point cluster, claiming the hull.

    ref_occupancy (X, Y, Z) float, optional: the reference hull's inside fractions
    (``hull.occupancy_fractions``), which the motion searches then score against.
    """
    index = ref_hull.nonzero()
    state = SegmentationState(
        grid=grid, reference_frame=reference_frame, ref_hull=ref_hull, hull_index=index,
        hull_points=grid.index_to_world(index.to(tracks.points.dtype)), tracks=tracks, segments=[],
        folded=[reference_frame], masks=torch.zeros(0, index.shape[0], dtype=torch.bool, device=ref_hull.device),
    )
    if ref_occupancy is not None:
        state.occupancy[reference_frame] = ref_occupancy
    for points in clusters:
        _add_segment(state, points)
    return state


def counts(state: SegmentationState) -> dict:
    """Ambiguous and unassigned voxel counts (of the labels) and the number of segments, now."""
    claims = state.label_masks.sum(0)
    return {"ambiguous_voxels": int((claims >= 2).sum()), "unassigned_voxels": int((claims == 0).sum()),
            "segments": len(state.segments)}


def _add_segment(state: SegmentationState, points: tuple[int, ...], origin=None) -> Segment:
    seg = Segment(state.next_id, tuple(points), origin=origin)
    seg.motions[state.reference_frame] = RigidMotion.identity(device=state.ref_hull.device,
                                                              dtype=state.hull_points.dtype)
    seg.scores[state.reference_frame] = 1.0
    state.next_id += 1
    state.segments.append(seg)
    # a segment claims the hull until its first masks are computed; one found as unclaimed volume claims that
    # region only, which its first searches then score
    row = state.ref_hull.new_ones(1, state.masks.shape[1]) if origin is None else origin[None]
    state.masks = torch.cat([state.masks, row])
    state.exclusive = None
    return seg


def _forget(state: SegmentationState, seg: Segment) -> None:
    """Drop what the caches hold of a segment that is removed (its consistency rows and their reductions)."""
    for key in [k for k in state.consistency if k[0] == seg.id]:
        del state.consistency[key]
    for strict in (False, True):
        state.reduced.pop((seg.id, strict), None)


def _points(state, seg: Segment, frame: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The segment's points (P, 3) at the reference frame and at ``frame`` (NaN rows: missing)."""
    pts, tr = list(seg.points), state.tracks
    if not pts:
        empty = tr.points.new_zeros(0, 3)
        return empty, empty
    return tr.points[state.reference_frame, pts], tr.points[frame, pts]


def _present(state, seg: Segment, frame: int) -> int:
    """How many of the segment's points are present both at the reference frame and at ``frame``."""
    ref_pts, cur_pts = _points(state, seg, frame)
    return int((~(torch.isnan(ref_pts).any(-1) | torch.isnan(cur_pts).any(-1))).sum())


def _search_target(state: SegmentationState, frame: int) -> torch.Tensor:
    """(X, Y, Z) what the motion searches score ``frame`` against: its inside fractions where given, else its
    bool hull (the reference frame's: ``ref_hull``)."""
    if frame in state.occupancy:
        return _read(state.occupancy, frame)
    return state.ref_hull if frame == state.reference_frame else _read(state.hulls, frame)


def _read(store, frame: int) -> torch.Tensor:
    """``store[frame]``; from a FrameStore, the decoded tensor it shares with repeated readers (none modifies it)."""
    return store.shared(frame) if isinstance(store, FrameStore) else store[frame]


def _scatter(volume: torch.Tensor, index: torch.Tensor, values: torch.Tensor) -> None:
    volume[index[:, 0], index[:, 1], index[:, 2]] = values.to(volume.dtype)
